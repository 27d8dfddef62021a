"""Bad data, service by service, on the in-memory bus: ranges (``wire.Bounds``), the plant's
clock (``pac.wire.ticks``), fusion's plausibility rules and quarantine
(``pac.fusion.plausibility``),
control admission and conflicts at the plant, heading-command limits, gates by id, hand-offs
only from the run's replicas. The real-process attacks are in ``test_attacks.py``.

References: the Gaussian bound ℓ ≤ −½·ln(2πS) with S ≥ R (eq. 7, 9 of the paper); the offline
covariance and gain sequences of ``pac.core.bank`` (paper §V), which a worker's own filter
(``pac.workers.hypothesis``) must follow exactly — checked here over a whole scenario.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import messages
import msgspec
import numpy as np
import pytest
from conftest import plausible_report
from hypothesis import given, settings
from hypothesis import strategies as st

from pac import wire
from pac.bus import BusSample, MemoryNetwork
from pac.core import scenario
from pac.core.scenario import Scenario
from pac.deploy.run import service_refusals, service_stats_path
from pac.fusion.plausibility import ReportCheck
from pac.fusion.service import Fusion, FusionConfig
from pac.plant.service import Plant, PlantConfig, wait_for_peers
from pac.runtime import LoopRef, write_stats
from pac.wire.ticks import (
    CONTROLS_PER_TICK,
    EPOCH_SILENCE_S,
    MAX_GAP,
    ProgressClock,
    TickClock,
)
from pac.workers.hypothesis import HypothesisFilter
from pac.workers.service import WorkerConfig, WorkerGroup

RUN = "r1"
V = wire.DEFAULT_VEHICLE


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return scenario.load("sim1", 20.0)


def measurement(k: int) -> bytes:
    """Measurement k of a vehicle at rest: z = 0, ψ_cmd = 0."""
    return messages.measurement(k, run=RUN, z=0.0, psi_cmd=0.0)


def raw(**fields: object) -> bytes:
    import msgpack
    out: bytes = msgpack.packb({"v": wire.PROTOCOL_VERSION, "epoch": 1, **fields})
    return out


# ------------------------------------------------------------------------------ ranges


def test_bounds_of_a_scenario_from_its_limits_and_R(sc: Scenario) -> None:
    b = wire.Bounds.for_scenario(sc)
    assert b.heading == 180.0 and b.state == 18_000.0 and b.control == b.applied == 1e6
    # closed form: S >= R, so l <= -ln(2 pi R)/2 (R = 0.1: 0.23235)
    assert math.isclose(b.loglik_max, -0.5 * math.log(2 * math.pi * 0.1), rel_tol=1e-15)
    assert math.isclose(b.loglik_max, 0.23235, abs_tol=1e-5)
    limited = wire.Bounds.for_scenario(scenario.from_dict(
        {**_base(sc), "plant": {**_base(sc)["plant"], "u_max": 5.0},
         "command": {"amplitude": 10.0, "switch_every": 10.0, "limit": 30.0}}))
    assert limited.applied == 5.0 and limited.control == 1e6  # u_i, u are not saturated
    assert limited.heading == 30.0 and limited.state == 3000.0


def _base(sc: Scenario) -> dict[str, object]:
    return {"name": "b", "dt": 0.1, "duration": 20.0,
            "plant": {"T": 0.3, "C": 150.0, "gain": 7680.0, "J_nominal": 2560.0},
            "noise": {"Q": 0.25, "R": 0.1}, "hypotheses": {"J_factors": [1.0, 2.0]},
            "truth": [{"t_start": 0.0, "J": 2560.0}],
            "command": {"amplitude": 10.0, "switch_every": 10.0}}


@pytest.mark.parametrize(("decoder", "payload", "field"), [
    (wire.decode_heading_command, raw(psi_cmd=1e308), "HeadingCommand.psi_cmd"),
    (wire.decode_heading_command, raw(psi_cmd=1e6), "HeadingCommand.psi_cmd"),
    (wire.decode_heading_command, raw(psi_cmd=-180.5), "HeadingCommand.psi_cmd"),
    (wire.decode_measurement, raw(run=RUN, k=3, t=0.3, z=1e300, u_applied=0.0, psi_cmd=0.0),
     "Measurement.z"),
    (wire.decode_measurement, raw(run=RUN, k=3, t=0.3, z=0.0, u_applied=2e6, psi_cmd=0.0),
     "Measurement.u_applied"),
    (wire.decode_measurement, raw(run=RUN, k=3, t=-1.0, z=0.0, u_applied=0.0, psi_cmd=0.0),
     "Measurement.t"),
    (wire.decode_worker_report, raw(run=RUN, k=3, wid="j1", theta={"J": 1.0}, loglik=50.0,
                                    u=0.0, x=[0.0, 0.0, 0.0], P=np.eye(3).tolist()),
     "WorkerReport.loglik"),
    (wire.decode_worker_report, raw(run=RUN, k=3, wid="j1", theta={"J": 1.0}, loglik=-1.0,
                                    u=1e308, x=[1e308] * 3, P=(1e308 * np.eye(3)).tolist()),
     "WorkerReport.u"),
    (wire.decode_fusion_control, raw(run=RUN, k=3, fid="a", u=0.0, posterior={"j1": 1.0},
                                     x=[0.0, 1e9, 0.0], alive=["j1"], missing=[],
                                     fallback=False, rejected=0), "FusionControl.x[1]"),
    (wire.decode_fusion_state, raw(run=RUN, k=3, fid="a", x=[0.0] * 3,
                                   P=(1e300 * np.eye(3)).tolist(), posterior={}),
     "FusionState.P[0][0]"),
])
def test_out_of_range_fields_are_refused_by_name(sc: Scenario, decoder: object, payload: bytes,
                                                 field: str) -> None:
    b = wire.Bounds.for_scenario(sc)
    with pytest.raises(wire.WireError) as err:
        decoder(payload, bounds=b)  # type: ignore[operator]
    assert err.value.reason is wire.RejectReason.RANGE and err.value.field == field
    assert field in str(err.value)
    decoder(payload)  # type: ignore[operator]  # finite: only the bounds refuse it


# ---------------------------------------------------------------------------- the clock


def test_tick_clock_ignores_an_isolated_jump_and_adopts_a_confirmed_one() -> None:
    c = TickClock()

    def seen(k: int, clock: TickClock = c, *, u: float | None = None, now: float = 0.0) -> bool:
        return clock.observe(k, 7, now, u)

    assert [seen(k) for k in range(5)] == [True] * 5
    assert not seen(4) and not seen(2)  # duplicate, late copy: no candidate
    assert c.unconfirmed == 0 and c.refusal is None
    assert not seen(4 + 999_999) and c.k == 4 and c.unconfirmed == 1  # isolated
    assert c.refusal is wire.RejectReason.TICK
    assert seen(5) and c.k == 5  # the real clock goes on
    c.heard_control(7, 0.5)  # a replica's u(7): the plant applied it in z(8)
    assert not seen(7, u=0.25) and seen(8, u=0.5) and c.k == 8  # one lost: a credible jump
    c.heard_control(40, -1.0)
    assert not seen(40) and seen(41, u=-1.0) and c.k == 41  # a credible jump
    assert not seen(50) and not seen(52) and c.unconfirmed == 5  # no continuation
    assert not seen(53) and c.refusal is wire.RejectReason.TICK  # no evidence: live, refused
    # without evidence once the clock has been silent (EPOCH_SILENCE_S): a partition healed
    assert seen(54, now=EPOCH_SILENCE_S) and c.k == 54
    assert not seen(54 + MAX_GAP + 1) and seen(54 + MAX_GAP + 2, now=2 * EPOCH_SILENCE_S)
    assert not seen(2) and seen(3, now=3 * EPOCH_SILENCE_S) and c.k == 3  # a jump back
    fresh = TickClock()  # a process joining a running loop: silent, no evidence needed
    assert not seen(1234, fresh) and seen(1235, fresh) and fresh.k == 1235
    assert seen(0, TickClock()) and not seen(3, TickClock())
    assert seen(1234, TickClock(trust_first=True))  # an observer attaching mid-run


def test_a_live_clock_takes_no_jump_without_a_control_that_the_plant_applied() -> None:
    """The attack of docs/security.md ("Two forged measurements"): two copies of a real
    measurement with k + 500 and k + 501 carry the u_applied of the tick they copied, which no
    replica published for k + 500: the live clock refuses both and goes on; the plant's own
    next tick continues."""
    c = TickClock()
    for k in range(21):
        c.heard_control(k, 0.1 * k)
        assert c.observe(k, 7, 0.01 * k, 0.1 * (k - 1) if k else 0.0)
    assert not c.observe(520, 7, 0.205, 1.9) and not c.observe(521, 7, 0.206, 1.9)
    assert (c.k, c.incredible, c.refusal) == (20, 1, wire.RejectReason.TICK)
    assert c.observe(21, 7, 0.21, 2.0) and c.k == 21
    # a forged control beside the real one is kept, bounded per tick
    for i in range(100):
        c.heard_control(21, 1000.0 + i)
    assert len(c.controls[21]) <= CONTROLS_PER_TICK
    c.heard_control(10**6, 1.0)  # far from the clock: not kept
    assert 10**6 not in c.controls


def test_a_live_clock_follows_the_plant_holding_a_control_when_no_replica_answers() -> None:
    """Every replica stopped: the plant holds u = 0.5 over the missed ticks (no control of
    them is heard) and its clock runs on; the clock, which saw ticks 21 and 22 carry the held
    control with no answer, takes a jump whose u_applied is that held control (zenoh dropped
    the measurements between), and no other one. In a loop whose replicas answer, a copy of
    its measurement carries a control they answered: refused."""
    c = TickClock()
    for k in range(21):
        c.heard_control(k, 0.1 * k if k < 20 else 0.5)
        assert c.observe(k, 7, 0.01 * k, 0.1 * (k - 1) if k else 0.0)
    assert not c.holding  # replicas answer
    assert not c.observe(520, 7, 0.21, 1.9) and not c.observe(521, 7, 0.211, 1.9)
    assert c.observe(21, 7, 0.22, 0.5) and c.observe(22, 7, 0.3, 0.5) and c.holding
    assert not c.observe(80, 7, 0.4, 0.5)  # a candidate: the plant's next tick confirms it
    assert not c.observe(81, 7, 0.41, 0.6)  # not the held control: no evidence
    assert not c.observe(80, 7, 0.42, 0.5) and c.observe(81, 7, 0.43, 0.5) and c.k == 81
    assert c.holding
    c.heard_control(81, 0.7)  # a replica answers again: the hold is over
    assert not c.observe(90, 7, 0.5, 0.5) and not c.observe(91, 7, 0.51, 0.5)
    assert c.observe(82, 7, 0.6, 0.7) and not c.holding


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 80), st.sampled_from([0.0, 1.0, 2.0]),
                          st.booleans()), max_size=60))
def test_a_live_clock_moves_only_by_one_or_by_evidence(
        steps: list[tuple[int, float, bool]]) -> None:
    """Whatever a forger sends (ticks, u_applied, controls), while the clock is live it moves
    to the next tick, or to a tick whose u_applied is a control heard for the tick before it,
    or the control the plant holds while no replica answers (a jump back within MAX_GAP is a
    duplicate: it never moves the clock)."""
    c = TickClock()
    assert c.observe(0, 7, 0.0, 0.0)
    for k, u, control in steps:
        if control:
            c.heard_control(k, u)
            continue
        before = c.k
        assert before is not None
        held = c.holding and u == c.u_last and not c.controls.get(before)
        credible = u in c.controls.get(k - 1, set()) or held
        took = c.observe(k, 7, 0.0, u)
        assert took == (c.k == k != before)
        if took:
            assert k == before + 1 or credible


def test_tick_clock_refuses_another_epoch_while_its_own_lives() -> None:
    """Epochs (docs/protocol.md §4.3): a previous start's measurements are refused under the
    same run id, even those that would continue the tick; a new start of the plant is taken
    once the held epoch has been silent for ``silence`` seconds."""
    c = TickClock(silence=3.0)
    assert c.observe(0, 7, 0.0) and c.observe(1, 7, 0.1)
    assert not c.observe(2, 5, 0.2) and c.refusal is wire.RejectReason.EPOCH  # a replay
    assert not c.observe(3, 5, 0.3) and not c.observe(0, 5, 0.4)
    assert (c.epoch, c.k, c.other_epoch) == (7, 1, 3)
    assert c.observe(2, 7, 0.5)
    # the plant dies and is started again: its new epoch from tick 0, once 7 is silent
    assert not c.observe(0, 9, 3.4) and c.refusal is wire.RejectReason.EPOCH  # 2.9 s
    assert c.observe(0, 9, 3.6) and (c.epoch, c.k) == (9, 0)
    assert not c.observe(3, 7, 3.7) and c.refusal is wire.RejectReason.EPOCH  # 7 is over
    # a new epoch first heard mid-run (silent for long): confirmed by its next tick
    assert not c.observe(40, 11, 10.0) and c.refusal is wire.RejectReason.EPOCH
    assert c.observe(41, 11, 10.1) and (c.epoch, c.k) == (11, 41)


def test_progress_clock_believes_a_jump_only_as_far_as_the_loop_could_go() -> None:
    c = ProgressClock(max_rate=1000.0)
    assert not c.observe(10**6, now=0.0) and c.k is None  # a first sample must be near 0
    assert c.observe(3, now=0.0) and c.k == 3
    assert not c.observe(3, now=0.1) and not c.observe(1, now=0.1)  # stale: nothing moves
    assert not c.observe(40, now=0.01)  # in 10 ms at 1000/s: 3 + 1 + 10 at most
    assert c.observe(14, now=0.01) and c.k == 14
    assert not c.observe(14 + 999_999, now=1.0) and c.k == 14  # far future: refused
    assert c.observe(1000, now=1.0) and c.k == 1000  # 990 ticks in 0.99 s: believable
    assert c.refused == 3


def test_offline_covariances_run_on_past_the_horizon_until_converged() -> None:
    """A 2 s scenario (20 ticks) with a plant that keeps going: a worker's own recursion past
    the horizon stays on the offline sequence (reference: the worker's filter, the same
    kalman functions) — fusion must not find its reports implausible there."""
    from pac.core.bank import hypothesis_sequences

    short = scenario.load("sim1", 2.0)
    seq = hypothesis_sequences(short)[0]
    assert len(seq.P) > short.steps + 50  # ~100 more ticks to converge to rounding
    f = HypothesisFilter(short, short.hypotheses[0], seq)
    check = ReportCheck(short)
    for k in range(400):
        out = f.step(k, 0.0, 0.0, 0.0)
        rep = wire.WorkerReport(run=RUN, epoch=1, k=k, wid="j1", theta={"J": 1.0},
                                loglik=out.loglik, u=out.u, x=out.x, P=out.P)
        assert check.problem(rep, 0.0) is None, k


# ------------------------------------------------------------------------ plausibility


def test_a_real_filter_is_plausible_every_tick_also_after_a_hand_off(sc: Scenario) -> None:
    """The worker's own filter (pac.workers.hypothesis) on the engine's noise follows the offline
    bank: every report plausible over the whole scenario, a hand-off included; lies are not."""
    from pac.core.bank import hypothesis_sequences
    from pac.engine.loops import draw_noise

    check = ReportCheck(sc)
    i = 1
    seqs = hypothesis_sequences(sc)
    f = HypothesisFilter(sc, sc.hypotheses[i], seqs[i])
    noise = draw_noise(sc, 3, 1)
    psi = sc.psi_cmd()
    for k in range(sc.steps):
        if k == 120:
            f.hand_off(k - 1, np.array([3.0, 0.5, -0.1]))  # a fused estimate from elsewhere
        out = f.step(k, float(noise.v[0, k, 0]) + 2.0, 0.5, float(psi[k]))
        rep = wire.WorkerReport(run=RUN, epoch=1, k=k, wid="j2", theta={"J": 1.0},
                                loglik=out.loglik, u=out.u, x=out.x, P=out.P)
        assert check.problem(rep, float(psi[k])) is None, k
    k = sc.steps - 1
    liar = {"loglik": check_bound(sc, i, k) + 1e-6, "u": rep.u + 1e-3,
            "P": tuple(map(tuple, 1.01 * np.asarray(rep.P)))}
    for name, value in liar.items():
        lie = msgspec.structs.replace(rep, **{name: value})
        assert check.problem(lie, float(psi[k])) is not None, name
    assert check.problem(rep, None) is None  # u unchecked without the tick's measurement
    assert check.problem(msgspec.structs.replace(rep, u=0.0), None) is None


def check_bound(sc: Scenario, i: int, k: int) -> float:
    from pac.core.bank import hypothesis_sequences
    return -0.5 * math.log(2 * math.pi * hypothesis_sequences(sc)[i].innovation_variance(k)[0, 0])


def make_fusion(sc: Scenario, **cfg: object) -> tuple[Fusion, list[wire.FusionControl]]:
    net = MemoryNetwork()
    controls: list[wire.FusionControl] = []
    net.bus().subscribe(wire.fusion_controls_expr(), lambda k, p: controls.append(
        wire.decode_fusion_control(p)))
    loop = LoopRef(sc, RUN, fusion_ids=cfg.pop("fusion_ids", None))  # type: ignore[arg-type]
    fusion = Fusion(FusionConfig(loop, fid="a", deadline=0.5, **cfg),  # type: ignore[arg-type]
                    net.bus())
    for w in sc.hypothesis_ids:
        fusion.on_liveliness(wire.alive_key(V, "worker", w), True)
    return fusion, controls


def send(fusion: Fusion, rep: wire.WorkerReport, now: float, key_wid: str | None = None) -> None:
    fusion.on_report(wire.worker_report_key(V, key_wid or rep.wid), rep.encode(), now)


def run_ticks(sc: Scenario, fusion: Fusion, ticks: range, forge: object = None,
              below: dict[str, float] | None = None) -> None:
    """Measurements and the four real (plausible) reports of each tick; ``forge(k)`` returns
    forged reports sent before the real ones."""
    for k in ticks:
        t = float(k)
        fusion.on_measurement(measurement(k), t)
        for rep in (forge(k) if callable(forge) else []):  # type: ignore[operator]
            send(fusion, rep, t)
        for w in sc.hypothesis_ids:
            send(fusion, plausible_report(sc, w, k, below=(below or {}).get(w, 0.0)),
                 t + 0.01)
        assert fusion.poll(t + 0.02) is not None


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_forged_implausible_reports_beside_the_real_ones_cost_nothing(sc: Scenario) -> None:
    ref, ref_controls = make_fusion(sc)
    run_ticks(sc, ref, range(20))
    fusion, controls = make_fusion(sc)

    def forge(k: int) -> list[wire.WorkerReport]:
        real = plausible_report(sc, "j1", k)
        return [msgspec.structs.replace(real, loglik=real.loglik + 50.0),
                msgspec.structs.replace(real, u=30.0),
                msgspec.structs.replace(real, P=((9.0, 0, 0), (0, 9.0, 0),
                                                            (0, 0, 9.0)))]

    run_ticks(sc, fusion, range(20), forge)
    assert [c.u for c in controls] == [c.u for c in ref_controls]
    assert [dict(c.posterior) for c in controls] == [dict(c.posterior) for c in ref_controls]
    # loglik + 50 is over the scenario's bound -ln(2 pi R)/2 already: refused at decoding
    assert fusion.rejects.count(wire.RejectReason.RANGE) == 20
    assert fusion.rejects.count(wire.RejectReason.IMPLAUSIBLE) == 40
    assert fusion.stats.implausible == {"j1": 40} and not fusion.quarantined
    assert controls[-1].implausible == {"j1": 40}  # shown to the monitor


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_a_persistent_liar_is_quarantined_and_reenters_at_the_floor(sc: Scenario) -> None:
    fusion, controls = make_fusion(sc)
    run_ticks(sc, fusion, range(5))
    liar_ticks = range(5, 5 + Fusion.QUARANTINE_AFTER + 2)
    waits = 0
    for k in liar_ticks:  # j1 lies alone (its real reports stopped): not its own LQ control
        fusion.on_measurement(measurement(k), float(k))
        real = plausible_report(sc, "j1", k)
        send(fusion, msgspec.structs.replace(real, u=real.u + 5.0), k)
        for w in sc.hypothesis_ids[1:]:
            send(fusion, plausible_report(sc, w, k), k + 0.01)
        if fusion.poll(k + 0.02) is None:  # its real report may still come: waited for
            waits += 1
            assert fusion.poll(k + 0.6) is not None, k  # its deadline
    assert waits == Fusion.QUARANTINE_AFTER  # then not waited for any more
    assert fusion.quarantined == {"j1"}
    assert controls[-1].quarantined == ("j1",) and "j1" not in controls[-1].posterior
    run_ticks(sc, fusion, range(liar_ticks.stop, liar_ticks.stop + 1),
              below={"j1": 0.0, "j2": 0.0, "j3": 0.0, "j4": 0.0})
    assert not fusion.quarantined
    # it re-entered at the floor (eq. 6 then moves it by the small differences of the four
    # bounds -ln(2 pi S_i)/2 at that tick: 0.2 % here)
    assert math.isclose(controls[-1].posterior["j1"], sc.floor, rel_tol=1e-2)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_far_future_reports_and_measurements_open_and_freeze_nothing(sc: Scenario) -> None:
    fusion, controls = make_fusion(sc)
    run_ticks(sc, fusion, range(3))
    fusion.on_measurement(measurement(2 + 999_999), 3.0)  # one forged copy, far ahead
    for k in (3 + Fusion.REPORT_LOOKAHEAD + 1, 400, 10**6):
        send(fusion, plausible_report(sc, "j1", k), 3.0)
    assert fusion.rejects.count(wire.RejectReason.TICK) == 4
    assert not fusion.pending and fusion.measured_k == 2
    run_ticks(sc, fusion, range(3, 10))  # the loop goes on, every tick complete
    assert [c.k for c in controls] == list(range(10))
    assert all(len(c.alive) == 4 for c in controls)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_a_duplicate_token_of_a_dead_worker_costs_only_a_few_deadline_waits(
        sc: Scenario) -> None:
    fusion, _ = make_fusion(sc)
    run_ticks(sc, fusion, range(3))
    waits = 0
    for k in range(3, 15):  # j1 died; another session's token for j1 stays up
        t = 10.0 * k
        fusion.on_measurement(measurement(k), t)
        for w in sc.hypothesis_ids[1:]:
            send(fusion, plausible_report(sc, w, k), t + 0.01)
        if fusion.poll(t + 0.02) is None:
            waits += 1
            assert fusion.poll(t + 0.6) is not None  # its deadline
    assert waits == Fusion.SILENT_AFTER
    assert "j1" in fusion.alive and fusion.awaited(15) == {"j2", "j3", "j4"}
    send(fusion, plausible_report(sc, "j1", 14), 150.0)  # late, but it is back: awaited again
    assert "j1" in fusion.awaited(15)


def test_a_replica_behind_awaits_no_worker_whose_reports_start_ahead_of_it(
        sc: Scenario) -> None:
    """Lockstep, replica a behind the plant (the loop ran on with another replica's controls):
    j1 went unheard after tick 2 and re-opened its session with a hand-off origin at tick 10,
    so its reports start there. a waits for j1 on its ``SILENT_AFTER`` ticks only, as for any
    worker gone silent, not on every tick up to 10 (which j1 never reports), and awaits it
    again from tick 10, whose report it holds."""
    fusion, controls = make_fusion(sc)
    run_ticks(sc, fusion, range(3))
    for k in range(3, 13):  # a hears all of it before it fuses tick 3
        fusion.on_measurement(measurement(k), 3.0)
        for w in sc.hypothesis_ids:
            if w != "j1" or k >= 10:
                send(fusion, plausible_report(sc, w, k), 3.01)
    assert "j1" in fusion.awaited(3)  # it reported tick 2
    for k in range(3 + Fusion.SILENT_AFTER, 10):
        assert fusion.awaited(k) == {"j2", "j3", "j4"}, k
    assert "j1" in fusion.awaited(10)
    assert fusion.poll(3.02) is None  # tick 3 waits for j1 ...
    while fusion.poll(3.6) is not None:  # ... up to its deadline, as tick 4 does
        pass
    assert fusion.stats.deadline_hits == Fusion.SILENT_AFTER
    assert [c.k for c in controls] == list(range(13))


def test_in_real_time_an_open_tick_is_closed_when_a_newer_measurement_is_in(
        sc: Scenario) -> None:
    fusion, _ = make_fusion(sc, speed=1.0)  # real time
    fusion.on_measurement(measurement(0), 0.0)
    for w in sc.hypothesis_ids[:2]:
        send(fusion, plausible_report(sc, w, 0), 0.01)
    assert fusion.poll(0.02) is None  # waiting for j3, j4
    fusion.on_measurement(measurement(1), 0.03)  # a burst: tick 1 is in
    c = fusion.poll(0.03)
    assert c is not None and c.k == 0 and set(c.alive) == {"j1", "j2"}
    assert fusion.stats.closed_early == 1
    lock, _ = make_fusion(sc)  # lockstep: the same events wait (replicas must agree)
    lock.on_measurement(measurement(0), 0.0)
    lock.on_measurement(measurement(1), 0.03)
    assert lock.poll(0.03) is None


def test_state_queries_are_rate_limited_and_adoption_only_from_replicas(sc: Scenario) -> None:
    fusion, _ = make_fusion(sc, fusion_ids=("a", "b"), state_queries_per_s=20.0)
    run_ticks(sc, fusion, range(2))
    replies = [fusion.state_reply("q") for _ in range(100)]
    assert sum(r is not None for r in replies) == 20  # the burst of one second
    assert fusion.rejects.count(wire.RejectReason.RATE) == 80
    fresh, _ = make_fusion(sc, fusion_ids=("a", "b"))
    for k in range(60, 62):
        fresh.on_measurement(measurement(k), 0.0)  # a fresh replica confirms tick 61
    assert fresh.adopt_pending and fresh.measured_k == 61
    state = wire.FusionState(run=RUN, epoch=1, k=60, fid="b", x=(1.0, 0.0, 0.0),
                             P=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
                             posterior={"j1": 0.7, "j2": 0.1, "j3": 0.1, "j4": 0.1})
    future = msgspec.structs.replace(state, k=10_060, fid="b")
    evil = msgspec.structs.replace(state, fid="zz")
    key = wire.fusion_state_key
    assert not fresh.adopt_peer_state([BusSample(key(V, "b"), future.encode()),
                                       BusSample(key(V, "zz"), evil.encode()),
                                       BusSample(key(V, "a"), state.encode())])  # fid b on a
    assert fresh.last_k < 0
    fresh.adopt_tried = False
    assert fresh.adopt_peer_state([BusSample(key(V, "b"), state.encode())])
    assert fresh.last_k == 60 and math.isclose(np.exp(fresh.core.logp[0]), 0.7)


def test_fusion_watches_the_tokens_of_its_bank_ids_only(sc: Scenario) -> None:
    """One liveliness watcher per id of the bank (docs/protocol.md §7): tokens of other ids
    (a flood of ``alive/worker/f<i>``, an observer's) reach no callback of the replica; a
    moving bank's newcomer is watched from its move, a retired id no longer."""
    net = MemoryNetwork()
    fusion = Fusion(FusionConfig(LoopRef(sc, RUN), fid="a"), net.bus())
    seen: list[tuple[str, bool]] = []
    fusion.watch_tokens(lambda key, up: seen.append((key, up)))
    other = net.bus()
    for ident in ("j1", "f0", "f1", "j10"):
        other.declare_token(wire.alive_key(V, "worker", ident))
    other.declare_token(wire.alive_key(V, "monitor", "j2"))
    assert seen == [(wire.alive_key(V, "worker", "j1"), True)]
    fusion.known = (fusion.known - {"j1"}) | {"f0"}  # as a move of j1 to f0 leaves it
    fusion.watch_tokens()
    assert seen[1:] == [(wire.alive_key(V, "worker", "f0"), True)]  # with history
    assert sorted(fusion.token_watchers) == ["f0", "j2", "j3", "j4"]
    other.close()
    assert sorted(seen[2:]) == [(wire.alive_key(V, "worker", "f0"), False)]


# ----------------------------------------------------------------------------- the plant


def make_plant(sc: Scenario, **cfg: object) -> Plant:
    plant = Plant(PlantConfig(LoopRef(sc, RUN, fusion_ids=("a", "b")), **cfg),  # type: ignore[arg-type]
                  MemoryNetwork().bus())
    plant.epoch = 1  # the epoch of the controls built here
    return plant


def control_sample(k: int, fid: str, u: float, key_fid: str | None = None) -> BusSample:
    """Replica ``fid``'s control of tick k (j1 alone), on ``key_fid``'s key (its own by
    default)."""
    return BusSample(wire.fusion_control_key(V, key_fid or fid), messages.control(
        k, u, fid=fid, run=RUN, posterior={"j1": 1.0}, x=(0.0, 0.0, 0.0)))


def test_the_plant_admits_controls_of_the_run_replicas_and_counts_conflicts(
        sc: Scenario) -> None:
    plant = make_plant(sc)
    assert plant.accept(control_sample(0, "b", 50.0, key_fid="a"), 0) is None  # fid != key
    assert plant.accept(control_sample(0, "evil", 50.0), 0) is None  # not a replica
    assert plant.accept(control_sample(5, "a", 50.0), 0) is None  # ahead of the tick
    assert plant.rejects.count(wire.RejectReason.MISMATCH) == 1
    assert plant.rejects.count(wire.RejectReason.ADMISSION) == 1
    assert plant.rejects.count(wire.RejectReason.TICK) == 1
    c = plant.accept(control_sample(0, "a", 1.5), 0)
    assert c is not None and c.u == 1.5 and plant.take(c, 0) is c
    b = plant.accept(control_sample(0, "b", 1.5), 1)  # the standby's copy
    assert b is not None and plant.take(b, 1) is None
    assert plant.stats.duplicates == 1 and plant.stats.conflicts == 0
    assert plant.accept(control_sample(0, "a", 50.0), 1) is None  # a second, different one
    assert plant.stats.conflicts == 1 and plant.summary()["conflicts"] == 1


def test_the_plant_publishes_progress_at_a_bounded_rate(
        sc: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """``pac run`` follows the progress key instead of every measurement: a copy of the
    measurement, at most every PROGRESS_PERIOD_S of wall time (here a tick every 4 ms)."""
    import pac.plant.service as plant_service

    now = [0.0]
    monkeypatch.setattr(plant_service.time, "monotonic", lambda: now[0])
    plant = make_plant(sc)
    watch = plant.bus.subscribe_queue(wire.vehicle_prefix(V) + "/plant/*")
    for k in range(30):
        now[0] = 0.004 * k
        plant.publish_tick()
        plant.vehicle.apply(0.0)
    got: dict[str, list[bytes]] = {}
    for sample in watch.drain():
        got.setdefault(sample.key, []).append(sample.payload)
    measurements, progress = got[wire.measurement_key(V)], got[wire.progress_key(V)]
    assert len(measurements) == 30
    # 0, 12, 24, ... ms: every third tick (the period is 10 ms)
    assert progress == measurements[::3]
    assert wire.parse_key(wire.progress_key(V)).kind is wire.KeyKind.PROGRESS


def test_heading_commands_limited_rate_limited_and_scheduled_by_tick(sc: Scenario) -> None:
    plant = make_plant(sc, commands_per_s=5.0)
    veh = plant.vehicle
    plant.apply_heading_commands([raw(psi_cmd=1e308), raw(psi_cmd=1e6), raw(psi_cmd=-200.0)])
    assert veh.psi_override is None
    assert plant.rejects.count(wire.RejectReason.RANGE) == 3
    plant.apply_heading_commands([wire.HeadingCommand(psi_cmd=20.0, k=3).encode()])
    assert veh.psi_override is None  # from tick 3 on
    for _ in range(3):
        veh.measure()
        veh.apply(0.0)
    plant.apply_heading_commands([])
    assert veh.k == 3 and veh.psi_cmd(3) == 20.0
    plant.apply_heading_commands([wire.HeadingCommand(psi_cmd=float(i)).encode()
                                  for i in range(100)])
    assert plant.stats.commands == 5  # a burst of commands_per_s, then refused
    assert plant.rejects.count(wire.RejectReason.RATE) == 96
    assert veh.psi_cmd(3) == 3.0  # the last accepted


def test_the_start_gate_counts_answers_of_the_run_ids_only(sc: Scenario) -> None:
    """The readiness round trip: answers from ids outside the bank or the replica set, and a
    replica that has not heard every worker, do not open the gate; the probes list the bank's
    workers a replica of the run does not hear (``Probe.unheard``)."""
    net = MemoryNetwork()
    plant_bus, other = net.bus(), net.bus()
    cfg = PlantConfig(LoopRef(sc, RUN, fusion_ids=("a",)), wait_workers=4, wait_fusion=1,
                      wait_timeout=0.6)

    unheard: list[tuple[str, ...]] = []

    def answer(heard: tuple[str, ...], workers: list[str], fids: list[str]) -> None:
        def on_probe(key: str, payload: bytes) -> None:
            probe = wire.decode_probe(payload)
            n = probe.n
            unheard.append(probe.unheard)
            for w in workers:
                other.publish(wire.ready_key(V, "worker", w),
                              wire.Ready(run=RUN, epoch=1, n=n, role="worker", id=w,
                                         heard=()).encode())
            for f in fids:
                other.publish(wire.ready_key(V, "fusion", f), wire.Ready(
                    run=RUN, epoch=1, n=n, role="fusion", id=f, heard=heard).encode())
        other.subscribe(wire.probe_key(V), on_probe)

    answer(("j1", "j2", "j3", "j9"), ["j1", "j2", "j3", "j9", "j10"], ["x", "a"])
    assert not wait_for_peers(plant_bus, cfg, threading.Event(), epoch=1)  # j4 missing, a heard 3
    assert unheard[0] == () and set(unheard[1:]) == {("j4",)}  # a's answer; x is no replica
    other.close()
    other = net.bus()
    answer(("j1", "j2", "j3", "j4"), ["j1", "j2", "j3", "j4"], ["a"])
    assert wait_for_peers(plant_bus, cfg, threading.Event(), epoch=1)


# ---------------------------------------------------------------------------- the worker


def test_a_worker_hands_off_only_from_a_replica_and_never_ahead(sc: Scenario) -> None:
    net = MemoryNetwork()
    peer = net.bus()
    group = WorkerGroup(WorkerConfig(LoopRef(sc, RUN, fusion_ids=("a", "b")), "j2"), net.bus())
    [worker] = group.workers
    P = ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0))

    def state(k: int, fid: str) -> bytes:
        return wire.FusionState(run=RUN, epoch=1, k=k, fid=fid, x=(5.0, 0, 0), P=P,
                                posterior={}).encode()

    peer.declare_queryable(wire.fusion_state_key(V, "zz"), lambda s: state(99, "zz"))
    peer.declare_queryable(wire.fusion_state_key(V, "b"), lambda s: state(10_099, "b"))
    [m] = group.accept([measurement(100), measurement(101)])  # a fresh worker confirms
    assert m.k == 101
    assert group.on_measurement(m) == [] and worker.filter.k is None  # no usable state
    assert group.rejects.count(wire.RejectReason.ADMISSION) == 1  # zz
    peer.declare_queryable(wire.fusion_state_key(V, "a"), lambda s: state(100, "a"))
    [rep] = group.on_measurement(wire.decode_measurement(measurement(101)))
    assert rep.k == 101 and worker.stats.handoffs == 1
    assert group.accept([measurement(101 + 999_999)]) == []  # isolated: ignored, counted
    # the first (a fresh worker: unconfirmed) and the far one
    assert group.rejects.count(wire.RejectReason.TICK) == 2 and worker.clock.k == 101


def test_a_process_of_several_hypotheses_publishes_what_each_alone_would(sc: Scenario) -> None:
    """j1, j2 and j3 in one worker process (``WorkerConfig.more``) on the in-memory bus: per
    tick one batch on ``worker/j1/reports`` (docs/protocol.md §6.3.1) and no report on the
    hypotheses' own keys, each entry byte for byte the report a process of that hypothesis
    alone publishes (docs/architecture.md §7); after a gap one fused-state query hands all
    three off; a probe is answered on each hypothesis's own ready key."""
    loop = LoopRef(sc, RUN, fusion_ids=("a",))
    wids = ("j1", "j2", "j3")

    def reports_of(make: list[tuple[str, ...]]) -> tuple[dict[tuple[str, int], bytes], int]:
        """Each hypothesis's report bytes by (its own report key, tick); the batches."""
        net = MemoryNetwork()
        out: dict[tuple[str, int], bytes] = {}
        batches: list[str] = []

        def batch(key: str, p: bytes) -> None:
            batches.append(key)
            for rep in wire.decode_worker_reports(p).reports:
                out.setdefault((wire.worker_report_key(V, rep.wid), rep.k), rep.encode())

        net.bus().subscribe(wire.worker_reports_expr(), lambda key, p: out.setdefault(
            (key, wire.decode_worker_report(p).k), p))
        net.bus().subscribe(wire.worker_batches_expr(), batch)
        groups = [WorkerGroup(WorkerConfig(loop, g[0], more=g[1:]), net.bus()) for g in make]
        for k in range(5):
            payload = messages.measurement(k, 0.1 * k, run=RUN, z=0.3 * k)
            for g in groups:
                assert len(g.on_measurements(g.accept([payload]))) == len(g.workers)
        assert set(batches) <= {wire.worker_batch_key(V, "j1")}
        return out, len(batches)

    together, batches = reports_of([wids])
    alone, none = reports_of([(w,) for w in wids])
    assert together == alone and (batches, none) == (5, 0)
    assert len(together) == 3 * 5
    net = MemoryNetwork()
    queries: list[str] = []
    peer = net.bus()

    def state(selector: str) -> bytes:
        queries.append(selector)
        return wire.FusionState(run=RUN, epoch=1, k=9, fid="a", x=(1.0, 0, 0),
                                P=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
                                posterior={}).encode()

    peer.declare_queryable(wire.fusion_state_key(V, "a"), state)
    ready: list[str] = []
    peer.subscribe(wire.ready_expr(V, wire.ROLE_WORKER), lambda key, p: ready.append(key))
    group = WorkerGroup(WorkerConfig(loop, "j1", more=("j2", "j3")), net.bus())
    group.accept([measurement(9)])  # a fresh clock: confirmed by the next
    reports = group.on_measurements(group.accept([measurement(10)]))
    assert [r.wid for r in reports] == list(wids) and len(queries) == 1
    assert all(w.stats.handoffs == 1 and w.filter.k == 10 for w in group.workers)
    group.on_probe(wire.Probe(run=RUN, epoch=1, n=3, unheard=()).encode())
    assert sorted(ready) == [wire.ready_key(V, wire.ROLE_WORKER, w) for w in wids]


def test_a_group_splits_its_batch_by_capacity_and_by_tick(sc: Scenario) -> None:
    """A batch holds at most ``capacity`` reports (``wire.batch_capacity``: the value limit
    of docs/protocol.md §4.2): 3 hypotheses at a capacity of 2 put 2 batches a tick; a
    hypothesis a tick behind the others (it needs the tick before) reports in a batch of its
    own tick."""
    net = MemoryNetwork()
    got: list[tuple[int, tuple[str, ...]]] = []
    net.bus().subscribe(wire.worker_batches_expr(), lambda key, p: got.append(
        (wire.decode_worker_reports(p, id="j1").reports[0].k,
         tuple(r.wid for r in wire.decode_worker_reports(p).reports))))
    group = WorkerGroup(WorkerConfig(LoopRef(sc, RUN), "j1", more=("j2", "j3")), net.bus())
    group.capacity = 2
    m0, m1, m2 = (wire.decode_measurement(measurement(k)) for k in range(3))
    assert len(group.on_measurements([m0])) == 3
    assert got == [(0, ("j1", "j2")), (0, ("j3",))]
    got.clear()
    group.workers[2].filter.k = None  # j3 lost its state (no replica to hand off from)
    assert len(group.on_measurements([m1])) == 2
    assert got == [(1, ("j1", "j2"))]
    got.clear()
    group.workers[1].filter.k = 0  # j2 a tick behind: it filters z(1), the others z(2)
    assert len(group.on_measurements([m1, m2])) == 2
    assert got == [(1, ("j2",)), (2, ("j1",))]


def test_the_services_count_refused_measurements_by_reason_for_the_summary(
        sc: Scenario, tmp_path: Path) -> None:
    """A worker and a replica refuse a measurement of another run, one out of range and, once
    their clock runs, one far ahead: each counts them among every refusal and apart, by reason,
    and writes both at exit where pac run's summary reads them (docs/outputs.md "loop":
    ``services_rejected``, ``refused_measurements``)."""
    net = MemoryNetwork()
    loop = LoopRef(sc, RUN, fusion_ids=("a", "b"))
    worker = WorkerGroup(WorkerConfig(loop, "j1"), net.bus())
    fusion = Fusion(FusionConfig(loop, fid="a"), net.bus())
    bad = [wire.Measurement(run="other", epoch=1, k=0, t=0.0, z=0.0, u_applied=0.0,
                            psi_cmd=0.0).encode(),
           raw(run=RUN, k=1, t=0.1, z=1e300, u_applied=0.0, psi_cmd=0.0)]
    worker.accept([measurement(0), *bad, measurement(1), measurement(1 + 500)])
    for m in (measurement(0), *bad, measurement(1), measurement(1 + 500)):
        fusion.on_measurement(m, 0.0)
    fusion.on_report(wire.worker_report_key(V, "j2"), b"\x00", 0.0)  # not a measurement
    expected = {"run": 1, "range": 1, "tick": 1}
    for service in (worker, fusion):
        assert service.refused_measurements.snapshot() == expected
        assert service.rejects.count(wire.RejectReason.TICK) == 1
    assert fusion.rejects.total == 4  # and the report
    for name, service in (("worker-j1", worker), ("fusion-a", fusion)):
        write_stats(service_stats_path(tmp_path, name), service.rejects,
                    service.refused_measurements)
    got = service_refusals(tmp_path, ["worker-j1", "fusion-a", "fusion-b"])  # b wrote none
    assert got["refused_measurements"] == {"worker-j1": expected, "fusion-a": expected}
    assert got["services_rejected"]["fusion-a"] == {**expected, "not_map": 1}


def test_a_worker_whose_report_would_be_out_of_range_drops_it_and_hands_off(
        sc: Scenario) -> None:
    """u_applied = 1e6 V (the default range's edge) drives the acceleration estimate to about
    K·dt·u = 10 · 0.1 · 1e6 = 1e6 deg/s², past the state bound 18 000: the report is dropped
    (``output``), nothing is published, and the filter will hand off afresh."""
    net = MemoryNetwork()
    published: list[bytes] = []
    net.bus().subscribe(wire.worker_reports_expr(), lambda k, p: published.append(p))
    group = WorkerGroup(WorkerConfig(LoopRef(sc, RUN), "j1"), net.bus())
    m0, m1 = group.accept([measurement(0), wire.Measurement(
        run=RUN, epoch=1, k=1, t=0.1, z=0.0, u_applied=1e6, psi_cmd=0.0).encode()])
    assert len(group.on_measurement(m0)) == 1
    assert group.on_measurement(m1) == [] and group.workers[0].filter.k is None
    assert group.rejects.count(wire.RejectReason.OUTPUT) == 1 and len(published) == 1
