"""Replicas agree, or say so: the agreement rule and the vote (``pac.core.replicas``), the
plant's vote and its comparison of every replica's control with the one applied, and a
replica's re-adoption of a peer's state after it fell behind — the services on the in-memory
bus. The real-process cases (a lying replica outvoted, a replica stopped for 3 s) are in
tests/system/test_attacks.py.

Reference: docs/protocol.md §3 ("Which control is applied") and §8.1 ("Replica
re-adoption"); the agreement tolerance is ``replicas.AGREE_RTOL`` as documented there.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import messages
import numpy as np
import pytest
from conftest import ExactWorkers, memory_fusion

from pac import wire
from pac.bus import BusSample, MemoryNetwork
from pac.core import replicas, scenario
from pac.core.scenario import Scenario
from pac.fusion.service import BEHIND_TICKS, READOPT_FOR_S, Fusion
from pac.plant.service import Plant, PlantConfig
from pac.runtime import LoopRef

RUN = "r1"
V = wire.DEFAULT_VEHICLE


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return scenario.load("sim1", 20.0)


# -------------------------------------------------------------------------- the pure rule

def test_controls_agree_within_the_documented_tolerance_and_on_the_fallback_flag() -> None:
    tol = replicas.AGREE_RTOL
    assert replicas.agree(2.0, False, 2.0, False)
    assert replicas.agree(2.0, False, 2.0 * (1 + 0.5 * tol), False)
    assert not replicas.agree(2.0, False, 2.0 * (1 + 2 * tol), False)
    assert replicas.agree(0.0, False, 0.5 * tol, False)  # near 0: relative to 1 V
    assert not replicas.agree(0.0, True, 0.0, False)


def test_quorum_is_a_majority_from_three_replicas_else_the_first_valid() -> None:
    assert [replicas.quorum(n) for n in (1, 2, 3, 4, 5)] == [1, 1, 2, 3, 3]
    with pytest.raises(ValueError, match="replicas: expected >= 1, got 0"):
        replicas.quorum(0)


def test_the_first_control_a_quorum_agrees_with_is_elected() -> None:
    lie, real = (50.0, False), (1.25, False)
    assert replicas.elected([lie, real], 2) is None
    assert replicas.elected([lie, real, real], 2) == 1
    assert replicas.elected([lie], 1) == 0
    assert replicas.elected([(1.0, False), (2.0, False), (3.0, False)], 2) is None


# ------------------------------------------------------------------------------ the plant

class Loop:
    """A plant on the in-memory bus, its controls' queue, and a replicas' bus. Every tick's
    controls are on the bus before the plant waits, so tick 0 needs no start-up wait
    (``wait_timeout``, 30 s by default) beyond the 0.2 s deadline of the others."""

    def __init__(self, sc: Scenario, fids: tuple[str, ...]) -> None:
        net = MemoryNetwork()
        cfg = PlantConfig(LoopRef(sc, RUN, fusion_ids=fids), speed=None, deadline=0.2,
                          wait_timeout=0.2)
        self.plant = Plant(cfg, net.bus())
        self.queue = self.plant.bus.subscribe_queue(wire.fusion_controls_expr(V))
        self.replicas = net.bus()


def make_plant(sc: Scenario, fids: tuple[str, ...]) -> tuple[Plant, Loop]:
    loop = Loop(sc, fids)
    return loop.plant, loop


def control(k: int, fid: str, u: float, epoch: int) -> bytes:
    """Replica ``fid``'s control of tick k, j1 alone, under the plant start ``epoch``."""
    return messages.control(k, u, fid=fid, run=RUN, epoch=epoch, posterior={"j1": 1.0},
                            x=(0.0, 0.0, 0.0))


def tick(plant: Plant, loop: Loop, sends: list[tuple[str, float]],
         late: Sequence[tuple[int, str, float]] = ()) -> wire.FusionControl | None:
    """One tick of the plant: its measurement, then ``late`` (k, fid, u) controls of earlier
    ticks and ``sends`` (fid, u) for this tick, in that order, then the plant's wait."""
    published = time.monotonic()
    k, z, psi = plant.publish_tick()
    for j, fid, u in late:
        loop.replicas.publish(wire.fusion_control_key(V, fid), control(j, fid, u, plant.epoch))
    for fid, u in sends:
        loop.replicas.publish(wire.fusion_control_key(V, fid), control(k, fid, u, plant.epoch))
    c = plant.wait_control(loop.queue, None, k, published)
    plant.finish_tick(k, z, psi, c, None, published)
    return c


def test_with_three_replicas_a_lying_one_is_outvoted_and_counted(sc: Scenario) -> None:
    plant, loop = make_plant(sc, ("a", "b", "c"))
    c = tick(plant, loop, [("c", 50.0), ("a", 1.5), ("b", 1.5)])  # the liar first
    assert c is not None and c.fid == "a" and plant.vehicle.u_prev == 1.5
    c = tick(plant, loop, [("a", 0.5), ("c", 50.0), ("b", 0.5)])
    assert c is not None and c.u == 0.5
    s = plant.summary()
    assert s["disagreements"] == 2 and s["disagreements_by_replica"] == {"c": 2}
    assert s["missed_ticks"] == 0 and s["no_quorum_ticks"] == 0


def test_with_three_replicas_no_majority_holds_the_last_control(sc: Scenario) -> None:
    plant, loop = make_plant(sc, ("a", "b", "c"))
    assert tick(plant, loop, [("a", 1.0)]) is None  # one control is no majority of three
    assert tick(plant, loop, [("a", 1.0), ("b", 2.0), ("c", 3.0)]) is None
    s = plant.summary()
    assert s["missed_ticks"] == 2 and s["no_quorum_ticks"] == 2 and s["disagreements"] == 1
    assert plant.vehicle.u_prev == 0.0  # held


def test_with_two_replicas_the_first_valid_is_applied_and_every_late_one_compared(
        sc: Scenario) -> None:
    """A liar under b's id comes first every tick and is applied; the real replicas' controls
    arrive more than 64 ticks late (beyond the conflict window) and are still compared."""
    plant, loop = make_plant(sc, ("a", "b"))
    n = 100
    for _ in range(n):
        c = tick(plant, loop, [("b", 50.0)])
        assert c is not None and c.u == 50.0
    tick(plant, loop, [("b", 50.0)], late=[(j, "a", 1.0) for j in range(n)])
    s = plant.summary()
    assert s["disagreements"] == n and s["disagreements_by_replica"] == {"a": n}
    assert s["conflicts"] == 0


def test_replicas_that_agree_count_no_disagreement(sc: Scenario) -> None:
    plant, loop = make_plant(sc, ("a", "b", "c"))
    for _ in range(5):
        u = 0.75
        tick(plant, loop, [("a", u), ("b", u * (1 + 0.1 * replicas.AGREE_RTOL)), ("c", u)])
    s = plant.summary()
    assert s["disagreements"] == 0 and s["disagreements_by_replica"] == {}


def test_the_readoptions_of_each_replica_are_in_the_summary(sc: Scenario) -> None:
    plant, _ = make_plant(sc, ("a", "b"))
    c = wire.FusionControl(run=RUN, epoch=plant.epoch, k=0, fid="a", u=0.0, posterior={"j1": 1.0},
                           x=(0.0, 0.0, 0.0), alive=("j1",), missing=(), fallback=False,
                           readopted=2, rejected=0)
    got = plant.accept(BusSample(wire.fusion_control_key(V, "a"), c.encode()), 0)
    assert got is not None and plant.summary()["readoptions"] == {"a": 2}


# ------------------------------------------------------------------------------ fusion

#: each replica's workers: their own filters on a noise-free vehicle (what fusion's exact
#: check of reports accepts; tests/conftest.py)
WORKERS: dict[Fusion, ExactWorkers] = {}


def make_fusion(sc: Scenario, fusion_ids: tuple[str, ...] = ("a", "b"),
                speed: float | None = None) -> tuple[Fusion, list[wire.FusionControl]]:
    fusion, controls = memory_fusion(sc, fusion_ids, speed, run=RUN)
    WORKERS[fusion] = ExactWorkers(sc, sc.J_nominal, u=lambda k: 5.0 * (-1) ** (k // 3),
                                   run=RUN)
    return fusion, controls


def measure(fusion: Fusion, k: int, t: float = 0.0) -> None:
    fusion.on_measurement(WORKERS[fusion].measurement(k).encode(), t)


def report(fusion: Fusion, wid: str, k: int, t: float = 0.0) -> None:
    fusion.on_report(wire.worker_report_key(V, wid), WORKERS[fusion].report(wid, k).encode(), t)


def feed(sc: Scenario, fusion: Fusion, ticks: range, t: float = 0.0) -> None:
    for k in ticks:
        measure(fusion, k, t)
        for w in sc.hypothesis_ids:
            report(fusion, w, k, t)


def peer_state(k: int) -> BusSample:
    st = wire.FusionState(run=RUN, epoch=1, k=k, fid="b", x=(1.0, 0.0, 0.0),
                          P=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
                          posterior={"j1": 0.7, "j2": 0.1, "j3": 0.1, "j4": 0.1})
    return BusSample(wire.fusion_state_key(V, "b"), st.encode())


def fuse_all(fusion: Fusion, now: float) -> None:
    while fusion.seen_at and fusion.poll(now) is not None:
        pass


def test_a_replica_that_skipped_ticks_readopts_before_it_publishes(sc: Scenario) -> None:
    fusion, controls = make_fusion(sc)
    feed(sc, fusion, range(5))
    fuse_all(fusion, 0.0)
    assert fusion.last_k == 4 and len(controls) == 5
    # it lost ticks 5-39 (stopped for 5 s: its clock went silent, so 40 is confirmed by 41
    # without a control of tick 39 as evidence, docs/protocol.md §8.1)
    feed(sc, fusion, range(40, 43), 5.0)
    fuse_all(fusion, 5.0)
    assert fusion.readopt_pending and len(controls) == 5  # nothing published while behind
    assert not fusion.adopt_peer_state([peer_state(39 + 60)])  # ahead of the plant's clock
    fusion.readopt_pending = True
    assert fusion.adopt_peer_state([peer_state(41)])
    assert fusion.last_k == 41 and fusion.stats.readopted == 1
    assert np.isclose(np.exp(fusion.core.logp[0]), 0.7)
    fuse_all(fusion, 0.0)
    assert [c.k for c in controls[5:]] == [42] and controls[-1].readopted == 1


def test_a_replica_far_behind_the_clock_readopts_once_per_episode(sc: Scenario) -> None:
    """Real time (a period of 1 s here): a replica the plant's clock runs ahead of by more than
    BEHIND_TICKS re-adopts. In lockstep it catches up from its backlog exactly instead (its
    chains intact: a re-adopting replica knows none of them)."""
    lock, _ = make_fusion(sc)
    feed(sc, lock, range(3))
    fuse_all(lock, 0.0)
    for k in range(3, 3 + BEHIND_TICKS + 2):
        measure(lock, k)
    assert not lock.fell_behind(3) and not lock.readopt_pending
    fusion, _ = make_fusion(sc, speed=0.1)
    feed(sc, fusion, range(3))
    fuse_all(fusion, 0.0)
    lag = BEHIND_TICKS + 2
    for k in range(3, 3 + lag):  # the clock runs on; only the measurements reach it
        measure(fusion, k)
    assert fusion.poll(10.0) is None and fusion.readopt_pending
    assert not fusion.adopt_peer_state([], now=0.0)  # no peer answers: its own state
    fusion.poll(10.0)  # tick 3 closes (no report of it, a newer one is in: no control)
    assert fusion.last_k == 3 and not fusion.readopt_pending  # not asked again
    assert fusion.stats.readopted == 0


def test_a_replica_whose_loop_stalled_readopts_first(sc: Scenario) -> None:
    fusion, controls = make_fusion(sc)
    fusion.stalled(3.0)
    assert not fusion.readopt_pending  # nothing fused yet: nothing stale
    feed(sc, fusion, range(3))
    fuse_all(fusion, 0.0)
    feed(sc, fusion, range(3, 5))
    fusion.stalled(3.0)
    assert fusion.poll(0.0) is None and len(controls) == 3
    # its links may still be down: no answer, it asks again until READOPT_FOR_S has passed
    assert not fusion.adopt_peer_state([], now=fusion.readopt_until - 1.0)
    assert fusion.readopt_pending and fusion.poll(0.0) is None
    assert fusion.adopt_peer_state([peer_state(4)]) and fusion.last_k == 4
    assert fusion.stats.readopted == 1


def test_a_stalled_replica_gives_up_asking_when_no_peer_is_ahead_or_in_time(
        sc: Scenario) -> None:
    fusion, controls = make_fusion(sc)
    feed(sc, fusion, range(5))
    fuse_all(fusion, 0.0)
    fusion.stalled(3.0)
    assert not fusion.adopt_peer_state([peer_state(2)], now=0.0)  # b is not ahead of it
    assert not fusion.readopt_pending  # goes on with its own state at once
    fusion.stalled(3.0)
    assert not fusion.adopt_peer_state([], now=fusion.readopt_until)  # no answer in time
    assert not fusion.readopt_pending
    feed(sc, fusion, range(5, 6))
    fuse_all(fusion, 0.0)
    assert [c.k for c in controls] == list(range(6)) and fusion.stats.readopted == 0


def test_a_replica_without_peers_never_waits_to_readopt(sc: Scenario) -> None:
    fusion, _ = make_fusion(sc, fusion_ids=("a",))
    feed(sc, fusion, range(2))
    fuse_all(fusion, 0.0)
    fusion.stalled(3.0)
    # skipped ticks, far behind (its clock silent for 5 s): nobody to adopt from
    feed(sc, fusion, range(30, 32), 5.0)
    assert fusion.poll(5.0) is None and not fusion.readopt_pending  # waits for reports only
    assert fusion.poll(6.0) is not None  # and fuses at its deadline


def test_after_a_readoption_it_follows_its_peer_until_its_view_of_the_bank_is_whole(
        sc: Scenario) -> None:
    """A replica stopped past the link lease finds the workers' tokens gone from its view and
    back one by one (with their links): until they are all back it adopts its peer's newest
    state on every turn and fuses nothing; past ``READOPT_FOR_S`` it fuses again, awaiting
    the whole bank for a few ticks."""
    fusion, controls = make_fusion(sc)
    feed(sc, fusion, range(3))
    fuse_all(fusion, 0.0)
    for w in ("j2", "j3", "j4"):
        fusion.on_liveliness(wire.alive_key(V, "worker", w), False)
    fusion.stalled(3.0)
    t0 = fusion.readopt_until - READOPT_FOR_S
    measure(fusion, 3)  # the loop went on without it: b fused tick 3
    assert fusion.adopt_peer_state([peer_state(3)], now=t0)
    assert fusion.readopt_pending and fusion.poll(0.0) is None  # following
    feed(sc, fusion, range(4, 5))
    assert fusion.adopt_peer_state([peer_state(4)], now=t0 + 0.1)  # b's newer state
    assert fusion.last_k == 4 and fusion.readopt_pending and len(controls) == 3
    fusion.on_liveliness(wire.alive_key(V, "worker", "j2"), True)
    assert not fusion.adopt_peer_state([peer_state(4)], now=fusion.readopt_until)  # gives up
    assert not fusion.readopt_pending and fusion.stats.readopted == 1
    measure(fusion, 5)
    report(fusion, "j1", 5)
    assert fusion.poll(0.1) is None  # j1 alone does not complete tick 5: the whole bank
    for w in ("j2", "j3", "j4"):
        report(fusion, w, 5, 0.1)
    c = fusion.poll(0.1)
    assert c is not None and set(c.alive) == set(sc.hypothesis_ids) and c.readopted == 1


def test_a_following_replica_stops_following_when_its_tokens_are_back(sc: Scenario) -> None:
    fusion, _ = make_fusion(sc)
    feed(sc, fusion, range(3))
    fuse_all(fusion, 0.0)
    fusion.on_liveliness(wire.alive_key(V, "worker", "j4"), False)
    fusion.stalled(3.0)
    measure(fusion, 3)
    assert fusion.adopt_peer_state([peer_state(3)], now=0.0) and fusion.readopt_pending
    fusion.on_liveliness(wire.alive_key(V, "worker", "j4"), True)
    assert not fusion.adopt_peer_state([peer_state(3)], now=0.0)  # nothing newer: done
    assert not fusion.readopt_pending


def test_a_peer_stopped_as_long_is_adopted_but_not_followed(sc: Scenario) -> None:
    """Both replicas stopped at tick 2: the peer's state is of this replica's own last tick,
    so there is nothing newer to follow, and the replica fuses at once although a worker's
    token is not back in its view yet."""
    fusion, _ = make_fusion(sc)
    feed(sc, fusion, range(3))
    fuse_all(fusion, 0.0)
    fusion.on_liveliness(wire.alive_key(V, "worker", "j4"), False)
    fusion.stalled(3.0)
    assert fusion.adopt_peer_state([peer_state(2)], now=0.0)
    assert not fusion.readopt_pending and fusion.stats.readopted == 1


# ------------------------------------------------------------------------------ monitor

def test_the_monitor_counts_ticks_whose_replicas_disagree_and_shows_readoptions() -> None:
    """Controls of a and b for one tick: equal (within the agreement rule) count nothing;
    different count one disagreement per tick, however many replicas differ."""
    import io

    from rich.console import Console

    from pac.cli import monitor
    from pac.observe.telemetry import LoopView

    view = LoopView(V)

    def ctrl(k: int, fid: str, u: float, readopted: int = 0) -> None:
        c = wire.FusionControl(run=RUN, epoch=1, k=k, fid=fid, u=u, posterior={"j1": 1.0},
                               x=(0.0, 0.0, 0.0), alive=("j1",), missing=(), fallback=False,
                               readopted=readopted, rejected=0)
        view.on_sample(wire.fusion_control_key(V, fid), c.encode(), now=100.0)

    for k in range(3):
        view.on_sample(wire.measurement_key(V), wire.Measurement(
            run=RUN, epoch=1, k=k, t=0.1 * k, z=0.0, u_applied=0.0, psi_cmd=0.0).encode(),
            now=100.0)
    ctrl(0, "a", 1.0)
    ctrl(0, "b", 1.0 * (1 + 0.1 * replicas.AGREE_RTOL))
    assert view.disagreements == 0
    ctrl(1, "a", 1.0)
    ctrl(1, "b", 2.0, readopted=1)
    ctrl(1, "c", 3.0)
    assert view.disagreements == 1 and view.replicas["b"].readopted == 1
    line = monitor.format_line(view, now=100.0)
    assert "disagreements=1" in line and "readopted=b:1" in line
    console = Console(width=200, record=True, color_system=None, file=io.StringIO())
    console.print(monitor.render(view, now=100.0))
    assert "disagreements 1" in console.export_text()


def test_late_controls_are_compared_within_the_plants_window(
        sc: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """The plant keeps (u, fallback) of its last COMPARED_TICKS ticks (2**17; 8 here), so its
    memory is bounded in a loop that runs forever; a control later than that is not compared."""
    from pac.plant import service
    monkeypatch.setattr(service, "COMPARED_TICKS", 8)
    plant, loop = make_plant(sc, ("a", "b"))
    for _ in range(20):
        tick(plant, loop, [("b", 50.0)])
    tick(plant, loop, [("b", 50.0)], late=[(j, "a", 1.0) for j in range(20)])
    s = plant.summary()
    assert s["disagreements"] == 8 and s["disagreements_by_replica"] == {"a": 8}
    assert len(plant.reference) == 8 and max(plant.disagreed) == 19
