"""`pac monitor`'s states on a fake clock: waiting for a loop, running, run finished; restarts
per process and how long a token has been gone; an actuator-clipped control is applied, not
missed (docs/architecture.md §7, pac.observe.telemetry).

Messages are built with :mod:`pac.wire` (what the services publish); time is the ``now`` of
each event, so nothing sleeps. The Observer test runs on the in-memory bus.
"""

from __future__ import annotations

import io
from collections.abc import Iterator

import pytest
from messages import (
    CTRL_A,
    MEAS,
    MOVE,
    MOVED,
    RUN,
    SLOTS,
    WIDS,
    V,
    bank,
    control,
    measurement,
    report,
)
from rich.console import Console

from pac import wire
from pac.bus import MemoryNetwork
from pac.cli import monitor
from pac.observe.telemetry import FINISHED, RUNNING, WAITING, LoopView, Observer

EP = "tcp/127.0.0.1:7447"
PLANT, J4, FUSION_A = ("plant", "plant"), ("worker", "j4"), ("fusion", "a")


def token(role: str, ident: str) -> str:
    return wire.alive_key(V, role, ident)


def loop(S: int, u: list[float], u_max: float | None = None,
         skip: frozenset[int] = frozenset()) -> Iterator[tuple[str, bytes]]:
    """S ticks whose control for tick k is ``u[k]``; the plant applies it clipped to
    ±u_max (held for a tick in ``skip``, which gets no control)."""
    applied = 0.0
    for k in range(S):
        yield MEAS, measurement(k, applied)
        if k not in skip:
            yield CTRL_A, control(k, u[k])
            applied = u[k] if u_max is None else max(-u_max, min(u_max, u[k]))


def feed(view: LoopView, samples: Iterator[tuple[str, bytes]], t0: float = 0.0) -> None:
    for i, (key, payload) in enumerate(samples):
        view.on_sample(key, payload, now=t0 + 0.01 * i)


def up(view: LoopView, now: float = 0.0) -> None:
    for role, ident in (PLANT, FUSION_A, *(("worker", w) for w in WIDS)):
        view.on_liveliness(token(role, ident), True, now)


def text_of(view: LoopView, now: float) -> str:
    console = Console(width=160, record=True, color_system=None, file=io.StringIO())
    console.print(monitor.render(view, now=now, where=EP))
    return console.export_text()


def test_waiting_until_the_first_measurement() -> None:
    view = LoopView(V)
    assert view.state() == WAITING
    assert monitor.format_line(view, now=1.0, where=EP) == (
        f"waiting for a loop at {EP} … (no measurement yet)")
    assert f"waiting for a loop at {EP}" in text_of(view, 1.0)
    up(view)  # tokens alone are no loop running yet
    assert view.state() == WAITING
    feed(view, loop(2, [0.1, 0.2]), t0=1.0)
    assert view.state() == RUNNING
    assert monitor.format_line(view, now=2.0).startswith("k=1 ")


def test_run_finished_when_every_loop_token_goes_after_the_ticks() -> None:
    view = LoopView(V)
    up(view)
    feed(view, loop(5, [0.1] * 5))
    view.on_liveliness(token(*PLANT), False, 10.0)  # the plant's record ended first
    assert view.state() == RUNNING
    assert monitor.token_state(view, *PLANT, now=12.5) == "gone 2.5 s"
    assert "plant=gone2.5s" in monitor.format_line(view, now=12.5)
    view.on_liveliness(token("monitor", "monitor-1"), False, 10.5)  # an observer: no matter
    for ident in WIDS:
        view.on_liveliness(token("worker", ident), False, 11.0)
    assert view.state() == RUNNING  # fusion a is still up
    view.on_liveliness(token(*FUSION_A), False, 11.0)
    assert view.state() == FINISHED and view.finished_at == 11.0
    text = text_of(view, 13.0)
    assert "run finished" in text and "○ ended" in text and "gone" not in text
    line = monitor.format_line(view, now=13.0)
    assert line.startswith("k=4 ") and line.endswith("run finished")
    assert "plant=ended" in line and "gone=" not in line
    # the tokens of a new loop start it afresh: no restart counted
    up(view, 20.0)
    assert view.state() == RUNNING and view.restarts == {}


def test_tokens_gone_without_a_tick_are_no_finished_run() -> None:
    view = LoopView(V)
    up(view)
    for role, ident in (PLANT, FUSION_A, *(("worker", w) for w in WIDS)):
        view.on_liveliness(token(role, ident), False, 1.0)
    assert view.state() == WAITING


def test_a_measurement_after_finished_means_the_loop_goes_on() -> None:
    view = LoopView(V)
    up(view)
    feed(view, loop(3, [0.1] * 3))
    for role, ident in (PLANT, FUSION_A, *(("worker", w) for w in WIDS)):
        view.on_liveliness(token(role, ident), False, 5.0)
    assert view.state() == FINISHED
    view.on_sample(MEAS, measurement(3, 0.1), now=6.0)
    assert view.state() == RUNNING


def test_restarts_per_process_and_how_long_it_has_been_gone() -> None:
    """A worker whose token vanished and came back (a spare took its id) counts a restart."""
    view = LoopView(V)
    up(view)
    feed(view, loop(3, [0.1] * 3))
    view.on_liveliness(token(*J4), False, 10.0)
    assert view.gone_for(*J4, now=14.2) == pytest.approx(4.2)
    assert "○ gone 4.2 s" in text_of(view, 14.2)
    assert "gone=j4:4.2s" in monitor.format_line(view, now=14.2)
    view.on_liveliness(token(*J4), True, 14.3)
    assert view.restarts_of(*J4) == 1 and view.gone_for(*J4) is None
    view.on_liveliness(token(*J4), True, 14.4)  # the same token reported twice: no restart
    view.on_liveliness(token(*J4), False, 20.0)
    view.on_liveliness(token(*J4), True, 20.1)
    view.on_liveliness(token(*FUSION_A), False, 21.0)
    view.on_liveliness(token(*FUSION_A), True, 21.5)
    assert view.restarts_of(*J4) == 2 and view.restarts_of(*FUSION_A) == 1
    assert view.restarts_of(*PLANT) == 0
    line = monitor.format_line(view, now=22.0)
    assert "restarts=fusion-a:1,worker-j4:2" in line and "gone=" not in line
    assert view.snapshot(now=22.0)["restarts"] == {"fusion-a": 1, "worker-j4": 2}


U_BIG = [0.1, 0.2, 0.5, 0.6, -0.7, 0.2, 0.8, 0.9, 0.95, 0.1, 0.1]


def test_a_control_clipped_by_a_known_u_max_is_applied_not_missed() -> None:
    view = LoopView(V, u_max=0.3)
    feed(view, loop(len(U_BIG), U_BIG, u_max=0.3))
    assert view.judged_ticks == len(U_BIG) - 1
    assert view.missed_ticks == 0


def test_a_clipped_control_is_applied_when_the_limit_is_learned() -> None:
    """`pac monitor` does not know the scenario: the first clipped tick (its u_applied
    changed, so it was no hold) tells the limit."""
    view = LoopView(V)
    feed(view, loop(len(U_BIG), U_BIG, u_max=0.3))
    assert view.u_max == 0.3
    assert view.missed_ticks == 0 and view.judged_ticks == len(U_BIG) - 1


def test_a_held_tick_while_clipping_is_still_missed() -> None:
    """Tick 7 gets no control: the plant holds the clipped u(6); nothing seen was applied."""
    for u_max in (0.3, None):
        view = LoopView(V, u_max=u_max)
        feed(view, loop(len(U_BIG), U_BIG, u_max=0.3, skip=frozenset({7})))
        assert view.missed_ticks == 1, u_max


def test_without_a_limit_a_smaller_applied_value_is_a_miss() -> None:
    """No clipping in the loop: a control the plant did not apply (it held a smaller u of the
    same sign) stays a missed tick; nothing is learned from a hold."""
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (CTRL_A, control(0, 0.2)),
                (MEAS, measurement(1, 0.2)), (CTRL_A, control(1, 0.5)),
                (MEAS, measurement(2, 0.2)), (MEAS, measurement(3, 0.2))])
    assert view.missed_ticks == 1 and view.u_max is None


def test_the_observer_times_liveliness_events_as_received() -> None:
    net = MemoryNetwork()
    with net.bus() as plant_bus, net.bus() as obs_bus, Observer(obs_bus, V) as obs:
        handle = plant_bus.declare_token(token(*J4))
        assert obs.pump(timeout=5.0) == 1
        handle.close()
        assert obs.pump(timeout=5.0) == 1
        gone = obs.view.gone_for(*J4)
        assert gone is not None and 0.0 <= gone < 5.0
        plant_bus.declare_token(token(*J4))
        assert obs.pump(timeout=5.0) == 1
        assert obs.view.restarts_of(*J4) == 1


# -- a moving bank (docs/protocol.md §6.9) ---------------------------------------------------

C0 = 150.0


def moving_loop(S: int = 6) -> Iterator[tuple[str, bytes]]:
    """The scenario's bank from tick 0; at tick 2 the rule moves: m1 takes j1's slot 0 from
    tick 3 on (both replicas publish the Bank)."""
    yield bank(0, SLOTS)
    applied = 0.0
    for k in range(S):
        yield MEAS, measurement(k, applied)
        ids = tuple(s.id for s in (SLOTS if k <= MOVE.k else MOVED))
        if k >= MOVE.k + 1:
            yield wire.worker_report_key(V, "m1"), report(k, "m1", theta={"J": 15360.0, "C": C0},
                                                          u=0.1)
        yield CTRL_A, control(k, 0.1, posterior=dict.fromkeys(ids, 1.0 / len(ids)))
        applied = 0.1
        if k == MOVE.k:
            yield bank(k + 1, MOVED, MOVE)
            yield bank(k + 1, MOVED, MOVE, fid="b")


def test_a_moving_bank_shows_its_slots_and_moves_and_a_retired_worker() -> None:
    view = LoopView(V)
    up(view)
    feed(view, moving_loop())
    view.on_liveliness(token("worker", "m1"), True, 1.0)
    assert view.rejected_total == 0 and view.ignored == 0  # m1 is no stranger
    assert view.bank_ids() == ["m1", "j2", "j3", "j4"] and view.slots_at(2) == SLOTS
    assert view.slots_at(3) == MOVED and view.moves_total == 1  # b's copy is the same move
    assert [h.wid for h in view.hypothesis_order()] == ["m1", "j2", "j3", "j4", "j1"]
    assert view.hypotheses["m1"].theta == {"J": 15360.0, "C": C0}
    assert monitor.token_state(view, "worker", "j1", now=2.0) == "retiring"
    view.on_liveliness(token("worker", "j1"), False, 2.0)  # the launcher stopped it
    assert monitor.token_state(view, "worker", "j1", now=3.0) == "retired"
    line = monitor.format_line(view, now=3.0)
    assert "gone=" not in line and "retired=j1" in line and "workers=4/4" in line
    assert "posterior=[m1:0.250 j2:0.250 j3:0.250 j4:0.250]" in line
    assert "bank=[m1:J=15360,C=150 j2:J=5120,C=150 j3:J=7680,C=150 j4:J=10240,C=150]" in line
    assert "moves=1 last_move=[tick 2: m1 J=15360 C=150 replaces j1 (slot 0, extend)]" in line
    text = text_of(view, 3.0)
    assert "moving bank (tick 3 on, 1 moves)" in text and "○ retired" in text
    assert "tick 2: m1 J=15360 C=150 replaces j1 (slot 0, extend)" in text
    assert "gone" not in text and "workers 4/4" in text
    snap = view.snapshot(now=3.0)["bank"]
    assert snap["k"] == 3 and snap["retired"] == ["j1"] and snap["moves_total"] == 1
    assert snap["slots"][0] == {"id": "m1", "J": 15360.0, "C": C0, "posterior": 0.25}
    assert snap["moves"][0]["added"] == {"id": "m1", "J": 15360.0, "C": C0}
    # a worker of the bank that vanishes is still gone, not retired
    view.on_liveliness(token("worker", "j2"), False, 4.0)
    assert "gone=j2:1.0s" in monitor.format_line(view, now=5.0)


def test_a_fixed_bank_shows_no_bank() -> None:
    view = LoopView(V)
    up(view)
    feed(view, loop(3, [0.1] * 3))
    assert view.bank is None and view.snapshot()["bank"] is None
    line = monitor.format_line(view, now=1.0)
    assert "bank=" not in line and "moves=" not in line and "workers=4/4" in line
    assert "hypotheses" in text_of(view, 1.0)


def test_a_bank_of_another_run_is_not_this_runs() -> None:
    view = LoopView(V, run=RUN)
    feed(view, [bank(0, SLOTS, run="other")])
    assert view.bank is None and view.rejected_by_kind() == {"fusion_bank": 1}
    follow = LoopView(V)
    feed(follow, [(MEAS, measurement(0, 0.0)), bank(3, MOVED, MOVE, run="other")])
    assert follow.bank is None and follow.ignored == 1 and not follow.is_retired("j1")


# ---------------------------------------------------------------------------------------------
# another model's names and units


def test_the_monitor_names_the_dc_motors_angle_and_parameters() -> None:
    """Reference: messages.model_loop (the true angle x1 = 0.5 k, θ true J = 0.01, b = 0.1)
    and the DC motor's scenario (angle in deg, J [kg m^2], b [N m s])."""
    from messages import DC_MOTOR, model_loop

    from pac.core import scenario

    sc = scenario.load(DC_MOTOR)
    view = LoopView(V, model=sc.model)
    thetas = {h.id: sc.model.theta(h.theta) for h in sc.hypotheses}
    feed(view, model_loop(3, 2, {"J": 0.01, "b": 0.1}, thetas))
    assert view.heading == 1.0 and view.x_true == {"angle": 1.0, "rate": 2.0}
    assert view.theta_true == {"J": 0.01, "b": 0.1} and view.J_true == 0.01
    assert view.parameter_names() == ["J", "b"]
    text = text_of(view, 0.1)
    row = next(line for line in text.splitlines() if "command" in line)
    assert row.split()[1:3] == ["angle", "+1.00°"]
    assert "command +10.00°  error -9.00°  z +1.00°  true J 0.01  b 0.1" in row
    assert "J [kg m^2]" in text and "b [N m s]" in text
    assert "0.005" in text and "0.04" in text  # the bank's J column
    assert "heading" not in text
    line = monitor.format_line(view, 0.1)
    assert "angle=1.000 cmd=10.000" in line and "heading" not in line


def test_the_monitor_of_a_five_state_model_shows_its_reference_in_its_unit() -> None:
    """Reference: messages.FIVE_STATES (reference x2, index 2, in m; θ = m1 [kg], k [N/m])
    and messages.model_loop (x2 = 0.5 k + 2)."""
    from messages import FIVE_STATES, model_loop

    view = LoopView(V, model=FIVE_STATES)
    feed(view, model_loop(2, 5, {"m1": 2.0, "k": 4.0}, {"h1": {"m1": 1.0, "k": 4.0}}))
    assert view.heading == 2.5 and list(view.x_true) == ["x1", "v1", "x2", "v2", "force"]
    assert [r.heading for r in view.history] == [2.0, 2.5]
    text = text_of(view, 0.1)
    row = next(line for line in text.splitlines() if "command" in line)
    assert row.split()[1:4] == ["x2", "+2.50", "m"]
    assert "command +10.00 m  error -7.50 m  z +0.50  true m1 2  k 4" in row
    assert "m1 [kg]" in text and "k [N/m]" in text
    assert "x2=2.500" in monitor.format_line(view, 0.1)
    # a report naming a parameter the scenario does not: a column of its own, no unit
    view.on_report(wire.WorkerReport(run=RUN, epoch=1, k=2, wid="h2", theta={"c": 0.5},
                                     loglik=-1.0, u=0.0, x=(0.0,) * 5,
                                     P=tuple(tuple(float(i == j) for j in range(5))
                                             for i in range(5))))
    assert view.parameter_names() == ["m1", "k", "c"]
