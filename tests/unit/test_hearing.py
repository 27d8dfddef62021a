"""An unheard worker (docs/protocol.md §7, "An unheard worker"): the rules that judge it
(``pac.workers.hearing.Hearing``, on injected times) and the worker service re-opening its
session when the replicas do not hear it, on the in-memory bus.

Reference: the rules as docs/protocol.md §7 states them; the service test's worker speaks
into a second network that no one listens on (``tests/split_bus.py``), as a worker whose
links to the replicas are gone does.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import messages
import pytest
from split_bus import SplitBus  # tests/split_bus.py

from pac import wire
from pac.bus import Bus, BusConfig, MemoryNetwork
from pac.core import scenario
from pac.runtime import LoopRef, plant_token_key
from pac.wire.ticks import MAX_GAP
from pac.workers import service as worker_service
from pac.workers.hearing import ANY, MIN_REPORTS, STALL_S, UNHEARD_S, Hearing
from pac.workers.service import WorkerConfig

W = UNHEARD_S


def speaking(h: Hearing, t0: float, t1: float, dt: float = 0.1, controlled: bool = True) -> float:
    """Reports every ``dt`` from ``t0`` to ``t1`` (loop turns in between), of measurements
    that applied a new control (``controlled``); the last time."""
    t = t0
    while t <= t1 + 1e-12:
        h.turn(t)
        h.reported(t, controlled=controlled)
        t += dt
    return t - dt


def test_probes_listing_the_worker_for_the_window_make_it_unheard() -> None:
    h = Hearing("j1")
    t = 0.0
    while t < W - 0.05:  # a probe every 0.1 s, each listing j1
        h.turn(t)
        h.probed(("j1", "j2"), t)
        assert h.unheard(t) is None
        t += 0.1
    h.turn(t)
    assert "probes have listed it" in (h.unheard(t) or "")
    h.probed(("j2",), t)  # a probe that no longer lists it: heard
    assert h.unheard(t) is None


def test_reports_no_replica_fuses_make_it_unheard_after_the_window_and_min_reports() -> None:
    h = Hearing("j1")
    t = speaking(h, 0.0, W)
    assert "no replica has fused" in (h.unheard(t) or "")
    # the time alone is not enough: one report, then the loop stops (the plant gone) ...
    h2 = Hearing("j1")
    h2.turn(0.0)
    h2.reported(0.0, controlled=True)
    for i in range(1, 100):
        h2.turn(0.1 * i)
        assert h2.unheard(0.1 * i) is None
    # ... or waits longer than its deadline (a moving bank's lockstep hold) between reports
    assert MIN_REPORTS == 2
    h2.reported(9.9, controlled=True)
    h2.turn(10.0)
    assert h2.unheard(10.0) is None and h2.reports[ANY] == 1


def test_a_plant_holding_its_control_is_no_one_s_deafness() -> None:
    """Every replica stopped: the plant holds its control (the same ``u_applied`` tick after
    tick), no control names anyone, and no worker re-opens for it."""
    h = Hearing("j1")
    t = 0.0
    while t < 3 * W:
        h.turn(t)
        h.reported(t, controlled=False)
        t += 0.1
    assert h.unheard(t) is None
    t = speaking(h, t, t + W - 0.2)  # a replica is back: the plant applies new controls
    assert h.unheard(t) is None  # the window starts with them
    t = speaking(h, t + 0.1, t + 0.3)
    assert "no replica has fused" in (h.unheard(t) or "")


def test_a_replica_that_names_it_keeps_it_heard() -> None:
    h = Hearing("j1")
    t = 0.0
    while t < 2 * W:
        h.turn(t)
        h.reported(t, controlled=True)
        h.control("a", ("j1", "j2"), t + 0.01)
        t += 0.1
    assert h.unheard(t) is None


def test_a_replica_heard_fusing_without_it_makes_it_unheard_one_not_heard_does_not() -> None:
    h = Hearing("j1")
    h.control("a", ("j1",), 0.0)
    h.control("b", ("j1",), 0.0)
    t = 0.1
    while t < W + 0.3:
        h.turn(t)
        h.reported(t, controlled=True)
        h.control("a", ("j1", "j2"), t + 0.01)  # a hears it
        h.control("b", ("j2",), t + 0.01)  # b publishes without it
        t += 0.1
    assert "fusion b fused without" in (h.unheard(t) or "")

    quiet = Hearing("j1")  # b heard once, then nothing more: dead, or unlinked from it
    quiet.control("a", ("j1",), 0.0)
    quiet.control("b", ("j1",), 0.0)
    t = 0.1
    while t < 2 * W:
        quiet.turn(t)
        quiet.reported(t, controlled=True)
        quiet.control("a", ("j1",), t + 0.01)
        t += 0.1
    assert quiet.unheard(t) is None


def test_a_replica_back_from_a_stall_is_judged_on_its_controls_since() -> None:
    """Both replicas stopped for 3 s (the plant holds its control), then back: their first
    controls may lack the worker while their links come back; only W of them count."""
    h = Hearing("j1")
    h.control("a", ("j1",), 0.0)
    h.control("b", ("j1",), 0.0)
    speaking(h, 0.1, 3.0, controlled=False)  # the plant holds its control
    for c in ("a", "b"):
        h.control(c, (), 3.0)  # back, without j1 yet
    assert h.unheard(3.0) is None
    t = 3.1
    while t < 3.0 + W - 0.05:
        h.turn(t)
        h.reported(t, controlled=True)
        h.control("a", ("j1",), t)
        h.control("b", ("j2",), t)
        assert h.unheard(t) is None
        t += 0.1
    t = 3.0 + W + 0.05
    h.turn(t)
    h.control("b", ("j2",), t)
    assert "fusion b fused without" in (h.unheard(t) or "")


def test_a_stall_forgets_what_was_sent_before_it() -> None:
    h = Hearing("j1")
    t = speaking(h, 0.0, W - 0.2)
    h.turn(t + STALL_S + 0.1)  # SIGSTOP: the loop did not turn
    assert h.unheard(t + STALL_S + 0.1) is None
    t = speaking(h, t + STALL_S + 0.2, t + STALL_S + 0.2 + W - 0.2)
    assert h.unheard(t) is None


def test_each_reopen_that_did_not_help_doubles_the_window_until_it_is_heard() -> None:
    h = Hearing("j1")
    t = speaking(h, 0.0, W)
    assert h.unheard(t) is not None
    h.reopened()
    t2 = speaking(h, t, t + W + 0.1)
    assert h.unheard(t2) is None and h.wait_s == 2 * W
    t3 = speaking(h, t2, t + 2 * W + 0.1)
    assert h.unheard(t3) is not None
    h.control("a", ("j1",), t3)
    assert h.reopens == 0 and h.wait_s == W


# ---------------------------------------------------------------- the service, in memory

SC = scenario.load("sim1")
RUN, EPOCH = "r-unheard", 21
TIMEOUT = 30.0  # bound on every wait [s]


def control(k: int, with_j1: bool) -> bytes:
    """Replica a's control of tick k: j1 fused, or the fallback without it."""
    return messages.control(k, 0.0, run=RUN, epoch=EPOCH,
                            posterior={"j1": 1.0} if with_j1 else {}, x=(0.0, 0.0, 0.0),
                            missing=() if with_j1 else ("j1",), fallback=not with_j1)


@pytest.mark.slow  # 3-4 s of the worker's real-time windows: in `make test`, not `test-fast`
def test_an_unheard_worker_reopens_its_session_and_is_heard_again() -> None:
    """First its probe answers go nowhere while the plant's probes list it as unheard; then,
    on its second session, its reports from the 5th on go nowhere while the replica's controls
    fuse without it. Each time it re-opens its session, and is heard on the next one."""
    net, nowhere = MemoryNetwork(), MemoryNetwork()
    sessions: list[int] = []
    sent = {"reports": 0}

    def factory(_cfg: BusConfig) -> Bus:
        sessions.append(len(sessions))
        n = len(sessions)
        if n == 1:
            return SplitBus(net.bus(), nowhere.bus(), lambda _key: False)
        if n == 2:
            def heard(key: str) -> bool:
                if key.endswith("/report"):
                    sent["reports"] += 1
                    return sent["reports"] <= 4
                return True
            return SplitBus(net.bus(), nowhere.bus(), heard)
        return net.bus()

    loop = LoopRef(SC, RUN, fusion_ids=("a",))
    stop = threading.Event()
    codes: list[int] = []
    worker = threading.Thread(target=lambda: codes.append(worker_service.main(
        WorkerConfig(loop, "j1"), stop, factory)))

    def until(cond: Callable[[], bool], what: str) -> None:
        end = time.monotonic() + TIMEOUT
        while not cond():
            assert time.monotonic() < end, what
            time.sleep(0.02)

    with net.bus() as plant, plant.subscribe_queue(wire.ready_expr(role="worker")) as ready, \
            plant.subscribe_queue(wire.worker_report_key(wire.DEFAULT_VEHICLE, "j1")) as reports:
        worker.start()
        try:
            n = 0
            t0 = time.monotonic()
            while not ready.drain():  # the plant's probes list j1 until its answer comes
                assert time.monotonic() < t0 + TIMEOUT, "j1 never answered a probe"
                plant.publish(wire.probe_key(), wire.Probe(run=RUN, epoch=EPOCH, n=n,
                                                           unheard=("j1",)).encode())
                n += 1
                time.sleep(0.05)
            assert len(sessions) == 2 and time.monotonic() - t0 >= UNHEARD_S
            k = 0
            t1 = time.monotonic()
            while len(sessions) < 3 or not reports.drain():
                assert time.monotonic() < t1 + TIMEOUT, "j1 never heard again"
                plant.publish(wire.measurement_key(), wire.Measurement(
                    run=RUN, epoch=EPOCH, k=k, t=k * SC.dt, z=0.0, u_applied=0.0,
                    psi_cmd=0.0).encode())
                time.sleep(0.03)
                plant.publish(wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a"),
                              control(k, sent["reports"] <= 4))
                k += 1
                time.sleep(0.02)
            assert time.monotonic() - t1 >= UNHEARD_S
        finally:
            stop.set()
            worker.join(TIMEOUT)
    assert not worker.is_alive() and codes == [0]


def test_a_worker_whose_plant_link_comes_back_reopens_and_waits_for_every_replica() -> None:
    """The plant's token goes and comes back on the worker's session (its link to the plant
    was lost and made again, docs/protocol.md §7 "A worker's links after a cut"): the worker
    re-opens its session, and on the new one declares its token only once the token of every
    replica of the run is in view (replica b's comes 0.3 s after the session opened)."""
    net = MemoryNetwork()
    sessions: list[float] = []

    def factory(_cfg: BusConfig) -> Bus:
        sessions.append(time.monotonic())
        return net.bus()

    loop = LoopRef(SC, RUN, fusion_ids=("a", "b"))
    stop = threading.Event()
    codes: list[int] = []
    worker = threading.Thread(target=lambda: codes.append(worker_service.main(
        WorkerConfig(loop, "j1"), stop, factory)))
    events: list[tuple[float, str, bool]] = []
    j1_token = wire.alive_key(wire.DEFAULT_VEHICLE, wire.ROLE_WORKER, "j1")

    def until(cond: Callable[[], bool], what: str) -> None:
        end = time.monotonic() + TIMEOUT
        while not cond():
            assert time.monotonic() < end, what
            time.sleep(0.01)

    with net.bus() as plant, net.bus() as fusion_a, net.bus() as fusion_b:
        fusion_a.declare_token(wire.alive_key(wire.DEFAULT_VEHICLE, wire.ROLE_FUSION, "a"))
        plant.watch_liveliness(j1_token, lambda k, up: events.append((time.monotonic(), k, up)))
        token = plant.declare_token(plant_token_key(wire.DEFAULT_VEHICLE))
        worker.start()
        try:
            until(lambda: any(up for _, _, up in events), "j1's token")
            token.close()  # the link to the plant is lost ...
            time.sleep(0.2)
            plant.declare_token(plant_token_key(wire.DEFAULT_VEHICLE))  # ... and made again
            until(lambda: len(sessions) == 2, "j1 re-opening its session")
            time.sleep(0.3)
            assert [up for _, _, up in events] == [True, False], "declared before b is in view"
            b_at = time.monotonic()
            fusion_b.declare_token(wire.alive_key(wire.DEFAULT_VEHICLE, wire.ROLE_FUSION, "b"))
            until(lambda: len(events) == 3, "j1's token on its new session")
            assert events[-1][2] and events[-1][0] >= b_at
        finally:
            stop.set()
            worker.join(TIMEOUT)
    assert not worker.is_alive() and codes == [0]


@pytest.mark.parametrize("field", ["unheard"])
def test_a_probe_lists_distinct_ids(field: str) -> None:
    with pytest.raises(wire.WireError, match=rf"Probe\.{field}"):
        wire.Probe(run=RUN, epoch=1, n=0, unheard=("j1", "j1"))
    with pytest.raises(wire.WireError, match=rf"Probe\.{field}"):
        wire.Probe(run=RUN, epoch=1, n=0, unheard=("a/b",))


def test_a_reopened_session_takes_the_loop_s_ticks_it_missed_without_evidence() -> None:
    """The loop runs on while the worker re-opens (about 0.5 s, some hundreds of lockstep
    ticks: more than the clock's ``MAX_GAP``, beyond which it keeps no control as evidence).
    After ``Worker.attach`` the clock takes the second measurement in a row past the gap, as
    a lapsed clock does (``TickClock.lapse``); a clock still on the old session refuses it
    for lack of evidence and the loop waits a fusion deadline per tick for the worker."""
    net = MemoryNetwork()

    def measurement(k: int) -> bytes:
        return messages.measurement(k, 0.1 * k, run=RUN, epoch=EPOCH, z=0.0, psi_cmd=0.0)

    with net.bus() as first, net.bus() as second:
        stale = worker_service.WorkerGroup(WorkerConfig(LoopRef(SC, RUN), "j1"), first)
        reopened = worker_service.WorkerGroup(WorkerConfig(LoopRef(SC, RUN), "j1"), first)
        for w in (stale, reopened):
            assert [m.k for m in w.accept([measurement(k) for k in range(10)])] == list(range(10))
        reopened.attach(second)
        far = 10 + MAX_GAP + 200
        for w in (stale, reopened):
            assert w.accept([measurement(far)]) == []  # one jump alone is never taken
        assert stale.accept([measurement(far + 1)]) == []
        assert [m.k for m in reopened.accept([measurement(far + 1)])] == [far + 1]
