"""Fusion logic without a network: FusionCore's maths (eq. 5–6 over the live bank) and the
Fusion service's tick bookkeeping on the in-memory bus. References: docs/architecture.md §4 (fusion
over
A(k), floor re-entry, safe fallback) and §7 (ticks fused in order, deadline, hot standby)."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import messages
import msgspec
import numpy as np
import pytest
from conftest import ExactWorkers, plausible_report

from pac import wire
from pac.bus import MemoryNetwork
from pac.core import bank, moving, partition, scenario
from pac.fusion.core import FALLBACK_CONTROL, FusionCore
from pac.fusion.service import Fusion, FusionConfig
from pac.runtime import LoopRef

RUN = "r1"


def report(wid: str, k: int, loglik: float, u: float = 1.0) -> wire.WorkerReport:
    """Worker ``wid``'s report of tick k with likelihood ``loglik`` (θ: J = 1)."""
    return messages.worker_report(k, wid, run=RUN, theta={"J": 1.0}, loglik=loglik, u=u)


@pytest.fixture
def sc() -> scenario.Scenario:
    return scenario.load("sim1")


def test_all_reporting_equals_the_engine_posterior_update(sc: scenario.Scenario) -> None:
    core = FusionCore(sc, "a", RUN)
    ll = np.array([-1.0, -2.0, -3.5, -0.5])
    c = core.fuse(0, {w: report(w, 0, v) for w, v in zip(sc.hypothesis_ids, ll, strict=True)})
    ref = np.exp(partition.posterior_update(partition.uniform_log_prior(4), ll,
                                             floor=sc.floor))
    got = np.array([c.control.posterior[w] for w in sc.hypothesis_ids])
    np.testing.assert_allclose(got, ref, rtol=1e-13)
    assert math.isclose(c.control.u, float(ref.sum()), rel_tol=1e-13)  # every u_i = 1


def test_late_worker_keeps_its_probability_gone_worker_reenters_at_floor(
        sc: scenario.Scenario) -> None:
    ids = sc.hypothesis_ids
    core = FusionCore(sc, "a", RUN)
    core.fuse(0, {w: report(w, 0, v) for w, v in zip(ids, [0.0, -3.0, -3.0, -3.0],
                                                      strict=True)})
    p0 = np.exp(core.logp).copy()
    # tick 1: j1 late (token up) -> held at p0[j1]; the others share 1 - p0[j1] by Bayes
    c = core.fuse(1, {w: report(w, 1, -1.0) for w in ids[1:]}, present=set(ids))
    p1 = np.exp(core.logp)
    assert math.isclose(p1[0], p0[0], rel_tol=1e-12)
    np.testing.assert_allclose(p1[1:] / p1[1:].sum(), p0[1:] / p0[1:].sum(), rtol=1e-12)
    assert "j1" not in c.control.posterior and "j1" in c.control.missing
    assert math.isclose(sum(c.control.posterior.values()), 1.0, rel_tol=1e-12)
    # tick 2: j1 back -> continues from its held probability (no floor re-entry)
    core.fuse(2, {w: report(w, 2, 0.0) for w in ids}, present=set(ids))
    assert np.exp(core.logp)[0] > 0.5
    # tick 3: j1 gone (no token) -> out of the bank; tick 4: back -> enters at the floor
    core.fuse(3, {w: report(w, 3, 0.0) for w in ids[1:]}, present=set(ids[1:]))
    assert np.isneginf(core.logp[0])
    core.fuse(4, {w: report(w, 4, 0.0) for w in ids}, present=set(ids))
    # enters at ε; a flat likelihood then keeps it there
    assert math.isclose(np.exp(core.logp)[0], sc.floor, rel_tol=1e-9)


def test_no_report_is_the_flagged_safe_fallback(sc: scenario.Scenario) -> None:
    core = FusionCore(sc, "a", RUN)
    before = core.logp.copy()
    c = core.fuse(0, {})
    assert c.control.fallback and c.control.u == FALLBACK_CONTROL and not c.control.alive
    assert c.state is not None and c.state.k == 0  # the prior, served for hand-offs
    np.testing.assert_array_equal(core.logp, before)  # the posterior is kept


def test_service_fuses_ticks_in_order_and_waits_for_live_workers(
        sc: scenario.Scenario) -> None:
    net = MemoryNetwork()
    bus = net.bus()
    controls: list[wire.FusionControl] = []
    bus.subscribe(wire.fusion_controls_expr(), lambda k, p: controls.append(
        wire.decode_fusion_control(p)))
    fusion = Fusion(FusionConfig(LoopRef(sc, RUN), fid="a", deadline=0.5), net.bus())
    for w in sc.hypothesis_ids:
        fusion.on_liveliness(wire.alive_key("auv0", "worker", w), True)
    meas = [wire.Measurement(run=RUN, epoch=1, k=k, t=0.1 * k, z=0.0, u_applied=0.0, psi_cmd=0.0)
            for k in range(2)]
    fusion.on_measurement(meas[0].encode(), now=0.0)
    fusion.on_measurement(meas[1].encode(), now=0.01)  # tick 1 begins before 0 is complete
    for w in sc.hypothesis_ids[:3]:
        fusion.on_report(wire.worker_report_key("auv0", w),
                         plausible_report(sc, w, 0).encode(), 0.02)
    assert fusion.poll(0.03) is None  # j4 alive but not in yet: wait (do not close early)
    fusion.on_report(wire.worker_report_key("auv0", "j4"),
                     plausible_report(sc, "j4", 0).encode(), 0.04)
    assert fusion.poll(0.05) is not None and controls[-1].k == 0
    assert len(controls[-1].alive) == 4
    assert fusion.poll(0.2) is None  # tick 1: no report yet, deadline at 0.51
    c = fusion.poll(0.52)
    assert c is not None and c.k == 1 and c.fallback
    # garbage and a report on another worker's key are rejected and counted
    fusion.on_report(wire.worker_report_key("auv0", "j2"),
                     plausible_report(sc, "j1", 1).encode(), 0.6)
    fusion.on_report(wire.worker_report_key("auv0", "j1"), b"\\x00garbage", 0.6)
    assert fusion.rejects.total == 2



# ------------------------------------------------------------------------- a moving bank
# Reference: the conventions of pac.core.moving (docs/protocol.md §6.9): the rule runs after
# p(k) over every slot in slot order; a move decided at k takes effect at k + 1, the newcomer in
# the retired slot's index, entering at the floor (partition.enter_at_floor) before Bayes.

DWELL_TICKS = 10


@pytest.fixture
def moving_sc() -> scenario.Scenario:
    sc = scenario.load("sim2")
    return dataclasses.replace(sc, bank=dataclasses.replace(sc.bank, moving=True, dwell=1.0))


@functools.cache
def offline(sc: scenario.Scenario, J: float, C: float) -> bank.HypothesisSequences:
    one = dataclasses.replace(sc, hypotheses=(scenario.Hypothesis("h", J, C),))
    return bank.hypothesis_sequences(one)[0]


def slot_report(sc: scenario.Scenario, slot: moving.Slot, k: int, below: float = 0.0
                ) -> wire.WorkerReport:
    """A plausible report of any θ at x = 0, ψ_cmd = 0 (as conftest.plausible_report, from the
    offline sequences of that θ alone)."""
    seq = offline(sc, slot.J, slot.C)
    P = seq.covariance(k)
    return wire.WorkerReport(
        run=RUN, epoch=1, k=k, wid=slot.id, theta={"J": slot.J, "C": slot.C},
        loglik=-0.5 * math.log(2 * math.pi * seq.innovation_variance(k)[0, 0]) - below, u=0.0,
        x=(0.0, 0.0, 0.0), P=tuple(tuple(float(v) for v in row) for row in 0.5 * (P + P.T)))


def favour_last(sc: scenario.Scenario, bank: moving.BankState, k: int
                ) -> dict[str, wire.WorkerReport]:
    """Reports of tick k in which the bank's last slot is by far the most likely."""
    n = len(bank.slots)
    return {s.id: slot_report(sc, s, k, below=0.0 if i == n - 1 else 5.0)
            for i, s in enumerate(bank.slots)}


def test_a_move_at_the_dwell_enters_the_newcomer_at_the_floor(
        moving_sc: scenario.Scenario) -> None:
    sc = moving_sc
    core = FusionCore(sc, "a", RUN)
    for k in range(DWELL_TICKS - 1):
        assert core.fuse(k, favour_last(sc, core.bank, k)).move is None
    k = DWELL_TICKS - 1  # j4 led above 0.9 from tick 0: its streak reaches the dwell here
    logp_k = core.logp.copy()
    reps = favour_last(sc, core.bank, k)
    fused = core.fuse(k, reps)
    ll = np.array([reps[w].loglik for w in sc.hypothesis_ids])
    ref_bank, ref_move = moving.decide(
        moving.BankState(moving.BankState.initial(sc.hypotheses).slots, 3, DWELL_TICKS - 1),
        k, np.exp(partition.posterior_update(logp_k, ll, floor=sc.floor)).tolist(), sc.bank,
        sc.dt)
    move = fused.move
    assert move is not None and move == ref_move and move.k == k
    assert (move.index, move.retired.id, move.added) == (0, "j1",
                                                         moving.Slot("m1", 10240.0 * 1.5, 150.0))
    assert core.ids == ["m1", "j2", "j3", "j4"] and core.bank == ref_bank
    assert np.isneginf(core.logp[0])
    assert fused.state is not None and fused.state.bank == wire.bank_snapshot(core.bank, ("J", "C"))
    assert "j1" in fused.state.posterior  # the state is p(k), before the move
    # tick k + 1: the retired j1's report is ignored, m1 enters at ε, the others share 1 − ε
    prev = partition.enter_at_floor(core.logp, 0, sc.floor)
    reps = favour_last(sc, core.bank, k + 1)
    reps["j1"] = slot_report(sc, moving.Slot("j1", 2560.0, 150.0), k + 1)
    ll = np.array([reps[w].loglik for w in core.ids])
    c = core.fuse(k + 1, reps).control
    ref = np.exp(partition.posterior_update(prev, ll, floor=sc.floor))
    np.testing.assert_allclose([c.posterior[w] for w in core.ids], ref, rtol=1e-12)
    assert set(c.posterior) == {"m1", "j2", "j3", "j4"}
    assert math.isclose(sum(c.posterior.values()), 1.0, rel_tol=1e-12)


def test_adopt_continues_a_moved_bank(moving_sc: scenario.Scenario) -> None:
    sc = moving_sc
    a = FusionCore(sc, "a", RUN)
    for k in range(DWELL_TICKS):
        fused = a.fuse(k, favour_last(sc, a.bank, k))
    assert fused.move is not None and fused.state is not None
    b = FusionCore(sc, "b", RUN)
    b.adopt(fused.state)
    assert b.bank == a.bank and b.ids == a.ids
    np.testing.assert_array_equal(b.logp, a.logp)
    reps = favour_last(sc, a.bank, DWELL_TICKS)
    ca, cb = a.fuse(DWELL_TICKS, reps).control, b.fuse(DWELL_TICKS, reps).control
    assert dict(ca.posterior) == dict(cb.posterior) and ca.u == cb.u


def square_wave(k: int) -> float:
    """±50 V every 3 ticks: excites the heading enough that the bank tells J apart within
    tens of ticks (a noise-free vehicle of J = 4·J0 makes j4 lead; in sim2 with a 1 s dwell
    the bank moves at tick 16)."""
    return 50.0 if (k // 3) % 2 else -50.0


def bank_fusion(loop: LoopRef) -> tuple[Fusion, list[wire.FusionControl], list[wire.Bank]]:
    """Replica a of ``loop`` on a memory bus, and the controls and Banks every replica
    publishes there."""
    net = MemoryNetwork()
    bus = net.bus()
    controls: list[wire.FusionControl] = []
    banks: list[wire.Bank] = []
    bus.subscribe(wire.fusion_controls_expr(), lambda k, p: controls.append(
        wire.decode_fusion_control(p)))
    bus.subscribe(wire.fusion_banks_expr(), lambda k, p: banks.append(
        wire.decode_bank(p, bounds=wire.Bounds.for_scenario(loop.scenario))))
    return Fusion(FusionConfig(loop, fid="a", deadline=0.5), net.bus()), controls, banks


def test_service_admits_the_newcomer_holds_the_control_and_publishes_the_bank(
        moving_sc: scenario.Scenario) -> None:
    sc = moving_sc
    fusion, controls, banks = bank_fusion(LoopRef(sc, RUN))
    for w in sc.hypothesis_ids:
        fusion.on_liveliness(wire.alive_key("auv0", "worker", w), True)
    ex = ExactWorkers(sc, 4 * 2560.0, u=square_wave, run=RUN)

    def tick(k: int, reports: dict[str, wire.WorkerReport], now: float) -> None:
        fusion.on_measurement(ex.measurement(k).encode(), now)
        for w, rep in reports.items():
            fusion.on_report(wire.worker_report_key("auv0", w), rep.encode(), now)

    k = 0
    while not banks or banks[-1].move is None:
        assert k < 60, "the bank never moved"
        tick(k, {w: ex.report(w, k) for w in fusion.core.ids}, float(k))
        fusion.poll(k + 0.01)
        k += 1
    k -= 1  # the move's tick
    assert [c.k for c in controls] == list(range(k))  # u(k) is held: m1 is not up yet
    assert banks[-1].k == k + 1 and banks[-1].move is not None
    assert banks[-1].slots[0] == wire.BankSlot(id="m1", theta={"J": 15360.0, "C": 150.0})
    assert banks[-1].added == 1
    assert fusion.known == {"m1", "j2", "j3", "j4"}
    assert not fusion.release(k + 0.02)
    fusion.on_liveliness(wire.alive_key("auv0", "worker", "m1"), True)
    assert not fusion.release(k + 0.03)  # its token alone: its routes are not proven yet
    fusion.on_worker_ready(wire.ready_key("auv0", wire.ROLE_WORKER, "m1"), wire.Ready(
        run=RUN, epoch=1, n=k, role=wire.ROLE_WORKER, id="m1",
        heard=()).encode())  # it answered the probe
    assert fusion.release(k + 0.04) and controls[-1].k == k
    # tick k + 1: m1 of the wrong θ is refused (mismatch), the retired j1 dropped silently;
    # m1 hands off from the fused x̂(k|k), the origin its first report is checked from
    m1 = {"J": 15360.0, "C": 150.0}
    ex.hand_off("m1", k, controls[-1].x, theta=m1)
    ex.hand_off("wrong", k, controls[-1].x, theta={"J": 10240.0, "C": 150.0})
    wrong = msgspec.structs.replace(ex.report("wrong", k + 1), wid="m1")
    before = fusion.rejects.snapshot().get("mismatch", 0)
    tick(k + 1, {"m1": wrong, "j1": ex.report("j1", k + 1)}, k + 1.0)
    assert fusion.rejects.snapshot().get("mismatch", 0) == before + 1
    assert fusion.poll(k + 1.01) is None  # m1 awaited: its token is up
    reps = {w: ex.report(w, k + 1, theta=m1 if w == "m1" else None) for w in fusion.core.ids}
    tick(k + 1, reps, k + 1.02)
    c = fusion.poll(k + 1.03)
    assert c is not None and c.k == k + 1 and set(c.alive) == {"m1", "j2", "j3", "j4"}
    assert not fusion.stats.implausible  # m1's report is the output of its filter
    assert math.isclose(c.posterior["m1"], sc.floor, rel_tol=0.5)  # entered at about ε
    assert "m1" in fusion.check.offline


def test_with_slot_keys_a_slot_s_key_speaks_only_for_the_hypothesis_the_slot_holds(
        moving_sc: scenario.Scenario) -> None:
    """A moving bank in the security profile (docs/security.md §12): workers' keys name their
    slots (``s<index>``). A report on slot 1's key is admitted only as slot 1's occupant (j2
    on slot 0's key, or the newcomer before its move, is a ``mismatch``); the newcomer takes
    its slot's token over from the worker it replaces, and the hold waits for a Ready on the
    slot's key that names the newcomer, not the retired worker's."""
    sc = moving_sc
    loop = LoopRef(sc, RUN, secure=Path("certs"))  # the memory bus opens no session
    fusion, controls, banks = bank_fusion(loop)
    slot_keys = loop.worker_key_ids
    for s in slot_keys:
        fusion.on_liveliness(wire.alive_key("auv0", "worker", s), True)
    assert fusion.alive == set(sc.hypothesis_ids) == fusion.known
    ex = ExactWorkers(sc, 4 * 2560.0, u=square_wave, run=RUN)

    def key(wid: str) -> str:
        return wire.worker_report_key("auv0", slot_keys[fusion.core.ids.index(wid)])

    def mismatches() -> int:
        return fusion.rejects.count(wire.RejectReason.MISMATCH)

    k = 0
    while not banks or banks[-1].move is None:
        assert k < 60, "the bank never moved"
        fusion.on_measurement(ex.measurement(k).encode(), float(k))
        if k == 1:  # j2 on slot 0's key; the newcomer-to-be on the slot it will take
            fusion.on_report(key("j1"), ex.report("j2", k).encode(), float(k))
            fusion.on_report(key("j1"), msgspec.structs.replace(ex.report("j1", k), wid="m1",
                                                            theta={"J": 15360.0, "C": 150.0}
                                                            ).encode(), float(k))
            assert mismatches() == 2
        for w in fusion.core.ids:
            fusion.on_report(key(w), ex.report(w, k).encode(), float(k))
        fusion.poll(k + 0.01)
        k += 1
    k -= 1  # the move's tick
    move = banks[-1].move
    assert move is not None and move.added.id == "m1" and move.retired.id == "j1"
    slot = wire.ready_key("auv0", wire.ROLE_WORKER, slot_keys[move.index])
    assert "m1" in fusion.alive  # the slot's token stands for its occupant now
    fusion.on_worker_ready(slot, wire.Ready(run=RUN, epoch=1, n=k, role=wire.ROLE_WORKER,
                                            id=slot_keys[move.index], wid="j1", heard=()).encode())
    assert not fusion.release(k + 0.02)  # the retired worker answered, not the newcomer
    fusion.on_worker_ready(slot, wire.Ready(run=RUN, epoch=1, n=k, role=wire.ROLE_WORKER,
                                            id=slot_keys[move.index], wid="m1", heard=()).encode())
    assert fusion.release(k + 0.03) and controls[-1].k == k
    assert slot_keys[move.index] in fusion.heard_key_ids()
    # tick k + 1: the retired j1 on its old slot's key is dropped silently, m1 admitted there
    m1 = {"J": 15360.0, "C": 150.0}
    ex.hand_off("m1", k, controls[-1].x, theta=m1)
    fusion.on_measurement(ex.measurement(k + 1).encode(), k + 1.0)
    before = mismatches()
    fusion.on_report(key("m1"), ex.report("j1", k + 1).encode(), k + 1.0)
    fusion.on_report(key("j2"), ex.report("m1", k + 1, theta=m1).encode(), k + 1.0)
    assert mismatches() == before + 1  # m1 on j2's slot
    for w in fusion.core.ids:
        fusion.on_report(key(w), ex.report(w, k + 1, theta=m1 if w == "m1" else None).encode(),
                         k + 1.0)
    c = fusion.poll(k + 1.01)
    assert c is not None and c.k == k + 1 and set(c.alive) == {"m1", "j2", "j3", "j4"}
    assert not fusion.stats.implausible
