"""Fusion's exact check of worker reports (``pac.fusion.plausibility.Chains``, ``pac.core.chain``)
and which events open a tick, on the in-memory bus.

Reference: a report of tick k is the output of the worker's own filter
(``pac.workers.hypothesis.HypothesisFilter``, docs/architecture.md §4) from its x̂_i(k−1|k−1),
or — a worker without a verified report of k − 1 — from the prior at tick 0 or a fused
x̂(k−1|k−1) of one of the run's replicas (docs/protocol.md §8.1). The reports below are made by
that filter (conftest.ExactWorkers) on a noise-free vehicle of J = J0 under a ±50 V square
wave, so that the estimates move every tick.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from conftest import ExactWorkers, memory_fusion

from pac import wire
from pac.core import chain, scenario
from pac.fusion.plausibility import Chains, ReportCheck
from pac.fusion.service import Fusion

RUN = "r1"
V = "auv0"


def square_wave(k: int) -> float:
    return 50.0 if (k // 3) % 2 else -50.0


@pytest.fixture(scope="module")
def sc() -> scenario.Scenario:
    return scenario.load("sim1")


def make(sc: scenario.Scenario, fusion_ids: tuple[str, ...] | None = None
         ) -> tuple[Fusion, list[wire.FusionControl], ExactWorkers]:
    fusion, controls = memory_fusion(sc, fusion_ids, run=RUN)
    return fusion, controls, ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)


def send(fusion: Fusion, rep: wire.WorkerReport, now: float) -> None:
    fusion.on_report(wire.worker_report_key(V, rep.wid), rep.encode(), now)


def tick(fusion: Fusion, ex: ExactWorkers, k: int, reports: list[wire.WorkerReport]
         ) -> wire.FusionControl:
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    for rep in reports:
        send(fusion, rep, k + 0.01)
    c = fusion.poll(k + 0.02) or fusion.poll(k + 0.6)  # complete, else at its deadline
    assert c is not None and c.k == k
    return c


def test_the_check_is_the_workers_own_filter(sc: scenario.Scenario) -> None:
    """pac.core.chain from the worker's previous estimate gives its report of the next tick to
    rounding: x̂ within 1e-13 of the tick's scale (X_RTOL, 1e-9, leaves four orders of
    magnitude), ℓ and u within 1e-12."""
    ex = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    check = ReportCheck(sc)
    x_prev = check.x0
    for k in range(30):
        rep = ex.report("j3", k)
        x, loglik, u = chain.expected_report(check.offline["j3"].model, k, x_prev,
                                             ex.measurement(k).outputs, ex.measurement(k).u_applied,
                                             ex.psi_cmd)
        scale = max(1.0, abs(ex.measurement(k).z), *map(abs, x_prev))
        np.testing.assert_allclose(x, rep.x, rtol=0, atol=1e-13 * scale)
        assert abs(loglik - rep.loglik) <= 1e-12 and abs(u - rep.u) <= 1e-12 * max(1, abs(u))
        x_prev = rep.x


def test_real_reports_pass_and_a_lost_report_is_carried_forward(sc: scenario.Scenario) -> None:
    fusion, _, ex = make(sc)
    for k in range(25):
        lost = 5 <= k <= 7  # j2's reports of ticks 5-7 never reach this replica
        c = tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids
                                 if not (lost and w == "j2")])
        assert set(c.alive) == set(sc.hypothesis_ids) - ({"j2"} if lost else set()), k
    assert not fusion.stats.implausible and not fusion.quarantined
    assert fusion.chains.x["j2"][0] == 24


def test_a_drifting_forger_is_implausible_and_says_by_how_much(sc: scenario.Scenario) -> None:
    """j2's own filter with a bias added to x̂, u consistent with it, exact P, ℓ of the real
    report: every offline rule holds; the exact check refuses it and the real report is fused."""
    fusion, _, ex = make(sc)
    for k in range(3):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
    k = 3
    real = ex.report("j2", k)
    L = fusion.check.offline["j2"].seq.gain(k)
    x = (real.x[0] + 1e-3, real.x[1], real.x[2])
    u = -float(L[0] * (x[0] - ex.psi_cmd) + L[1] * x[1] + L[2] * x[2])
    forged = msgspec.structs.replace(real, x=x, u=u)
    assert fusion.check.problem(forged, ex.psi_cmd) is None  # offline rules: plausible
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    send(fusion, forged, k + 0.001)
    for w in sc.hypothesis_ids:
        send(fusion, ex.report(w, k), k + 0.01)
    c = fusion.poll(k + 0.02)
    assert c is not None and set(c.alive) == set(sc.hypothesis_ids)
    assert fusion.stats.implausible == {"j2": 1}
    last = str(fusion.rejects.last)
    assert "x[0]" in last and repr(x[0]) in last and "differs by 0.001" in last, last


def test_junk_ahead_neither_opens_a_tick_nor_evicts_the_real_report(
        sc: scenario.Scenario) -> None:
    """Five offline-plausible junk reports of j1 for k + 1, sent as soon as tick k is fused:
    no tick opens (no deadline runs before z(k+1)); the real report, sent after its
    measurement, pushes the oldest out and is fused."""
    fusion, controls, ex = make(sc)
    for k in range(3):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
    k = 3
    real = ex.report("j1", k)
    for n in range(Fusion.MAX_CANDIDATES + 1):
        send(fusion, msgspec.structs.replace(real, x=(real.x[0], real.x[1] + n + 1, real.x[2]),
                                         u=real.u - float(fusion.check.offline["j1"].seq.gain(
                                             k)[1]) * (n + 1)), 10.0)
    assert not fusion.seen_at and fusion.poll(100.0) is None  # no tick without z(k)
    assert len(controls) == 3
    fusion.on_measurement(ex.measurement(k).encode(), 100.0)
    assert fusion.stats.implausible == {"j1": Fusion.MAX_CANDIDATES}  # checked once z(k) is in
    assert fusion.stats.evicted == 1
    for w in sc.hypothesis_ids:
        send(fusion, ex.report(w, k), 100.01)
    c = fusion.poll(100.02)  # complete: j1's real report is in
    assert c is not None and c.k == k and set(c.alive) == set(sc.hypothesis_ids)


def test_junk_after_the_real_report_cannot_evict_it_while_the_tick_before_is_open(
        sc: scenario.Scenario) -> None:
    """Tick k is still open here (j4's report is missing) when j1's real report of k + 1 and
    its measurement arrive, and then five offline-plausible junk reports of j1 for k + 1: the
    real one is verified at once from j1's verified report of k (docs/protocol.md §8.1), so
    the junk pushes nothing out and tick k + 1 fuses j1's real report."""
    fusion, _controls, ex = make(sc)
    for k in range(3):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
    k = 3
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    for w in ("j1", "j2", "j3"):
        send(fusion, ex.report(w, k), k + 0.01)
    assert fusion.poll(k + 0.02) is None  # j4 still awaited
    fusion.on_measurement(ex.measurement(k + 1).encode(), k + 0.03)
    real = ex.report("j1", k + 1)
    send(fusion, real, k + 0.04)
    gain = fusion.check.offline["j1"].seq.gain(k + 1)
    for n in range(Fusion.MAX_CANDIDATES + 1):
        send(fusion, msgspec.structs.replace(real, x=(real.x[0], real.x[1] + n + 1, real.x[2]),
                                         u=real.u - float(gain[1]) * (n + 1)), k + 0.05)
    assert fusion.stats.evicted == 0
    send(fusion, ex.report("j4", k), k + 0.06)
    c = fusion.poll(k + 0.07)
    assert c is not None and c.k == k
    for w in ("j2", "j3", "j4"):
        send(fusion, ex.report(w, k + 1), k + 0.08)
    c = fusion.poll(k + 0.09)  # complete: j1's real report kept
    assert c is not None and c.k == k + 1 and set(c.alive) == set(sc.hypothesis_ids)
    assert fusion.stats.implausible == {}  # junk after the worker's verified output: ignored


def test_a_restart_starts_from_a_fused_state_and_nowhere_else(sc: scenario.Scenario) -> None:
    """j3 is gone for ticks 5-8 and restarts at tick 9 from the fused x̂(8|8) this replica
    published: accepted. A report of tick 9 from any other origin is refused, and so is a
    restart claimed for j1, whose report of tick 8 was verified here."""
    fusion, controls, ex = make(sc)
    for k in range(9):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids
                             if not (w == "j3" and k >= 5)])
    fused_8 = controls[-1].x
    k = 9
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    elsewhere = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    for j in range(k):
        elsewhere.measurement(j)
    elsewhere.hand_off("j3", 8, np.array(fused_8) + np.array([0.5, 0.0, 0.0]))
    send(fusion, elsewhere.report("j3", k), k + 0.001)  # an arbitrary chain restart
    claim = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    claim.hand_off("j1", 8, fused_8)
    send(fusion, claim.report("j1", k), k + 0.001)  # a restart of a worker that did not stop
    assert fusion.stats.implausible == {"j3": 1, "j1": 1}
    ex.hand_off("j3", 8, fused_8)
    for w in sc.hypothesis_ids:
        send(fusion, ex.report(w, k), k + 0.01)
    c = fusion.poll(k + 0.02)
    assert c is not None and set(c.alive) == set(sc.hypothesis_ids)
    assert fusion.stats.implausible == {"j3": 1, "j1": 1}


def test_a_worker_whose_token_vanished_may_restart_after_a_verified_report(
        sc: scenario.Scenario) -> None:
    """j1 reports tick 8 (verified), is killed (its token vanishes) and a spare takes over in
    its name from the fused x̂(8|8): its report of tick 9 is accepted, and so is the next one
    on its new chain. Without the vanished token the same restart is refused (the test above):
    only a worker that went can come back from a fused state."""
    fusion, controls, ex = make(sc)
    for k in range(9):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
    fused_8 = controls[-1].x
    fusion.on_liveliness(wire.alive_key(V, "worker", "j1"), False)
    fusion.on_liveliness(wire.alive_key(V, "worker", "j1"), True)
    ex.hand_off("j1", 8, fused_8)
    for k in (9, 10):
        c = tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
        assert set(c.alive) == set(sc.hypothesis_ids)
    assert fusion.stats.implausible == {}
    assert fusion.chains.lost == set()  # the restart is over: j1 keeps its new chain


def test_a_restart_from_an_earlier_fused_state_is_stepped_through_the_measurements(
        sc: scenario.Scenario) -> None:
    """j3 is gone for ticks 5-8; it hands off from the fused x̂(7|7) and filters z(8) before
    its first report this replica gets, of tick 9 (its report of 8 came after tick 8 closed
    here): accepted, the origin stepped forward through z(8) as the worker's filter did."""
    fusion, controls, ex = make(sc)
    for k in range(9):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids
                             if not (w == "j3" and k >= 5)])
    ex.hand_off("j3", 7, controls[7].x)
    k = 9
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    for w in sc.hypothesis_ids:
        send(fusion, ex.report(w, k), k + 0.01)
    c = fusion.poll(k + 0.02)
    assert c is not None and c.k == k and "j3" in c.alive, c
    assert fusion.stats.implausible == {}


def test_a_peer_replicas_fused_state_is_an_origin_an_outsiders_is_not(
        sc: scenario.Scenario) -> None:
    """In real time two replicas may fuse different reports: j4 restarting from replica b's
    x̂(k−1|k−1) (learnt from b's control) is accepted at a; an origin on the control key of a
    replica the run does not have is not."""
    fusion, controls, ex = make(sc, fusion_ids=("a", "b"))
    for k in range(6):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids if w != "j4" or k < 4])
    own = controls[-1]
    for fid, dx in (("b", 0.25), ("evil", 0.5)):
        peer = msgspec.structs.replace(own, fid=fid, x=(own.x[0] + dx, own.x[1], own.x[2]))
        fusion.on_peer_control(wire.fusion_control_key(V, fid), peer.encode())
    k = 6
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    outsider = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    for j in range(k):
        outsider.measurement(j)
    outsider.hand_off("j4", 5, (own.x[0] + 0.5, own.x[1], own.x[2]))
    send(fusion, outsider.report("j4", k), k + 0.001)
    assert fusion.stats.implausible == {"j4": 1}
    ex.hand_off("j4", 5, (own.x[0] + 0.25, own.x[1], own.x[2]))
    for w in sc.hypothesis_ids:
        send(fusion, ex.report(w, k), k + 0.01)
    c = fusion.poll(k + 0.02)
    assert c is not None and "j4" in c.alive and fusion.stats.implausible == {"j4": 1}


def test_a_newcomer_starts_from_a_fused_state_an_adopting_replica_from_its_first_report(
        sc: scenario.Scenario) -> None:
    """Chains alone: a moving bank's newcomer (no chain) is accepted only from an origin; a
    replica that adopted a peer's state mid-run knows no chain and takes each worker's first
    offline-plausible report as its start."""
    ex = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    check = ReportCheck(sc)
    chains = Chains(check, sc.hypothesis_ids)
    fused = (0.3, -0.1, 0.02)
    chains.join("j2")  # as a newcomer: no chain
    chains.add_origin(4, fused)
    m = ex.measurement(5)
    for j in range(5):
        ex.measurement(j)
    ex.hand_off("j2", 4, fused)
    rep = ex.report("j2", 5)
    assert chains.verify(rep, m, None) is None
    elsewhere = msgspec.structs.replace(rep, x=(rep.x[0] + 1e-6, rep.x[1], rep.x[2]))
    assert chains.verify(elsewhere, m, None) is not None
    chains.forget_all(sc.hypothesis_ids)
    assert chains.candidates("j1", 5) is None  # unchained: the offline rules alone
    chains.advance(5, m, {"j1": ex.report("j1", 5)}, sc.hypothesis_ids)
    assert "j1" not in chains.unchained and chains.x["j1"][0] == 5


def test_a_restart_from_a_peer_state_that_arrives_after_the_report(
        sc: scenario.Scenario) -> None:
    """Real time: j4 restarts from replica b's x̂(5|5) and its report of tick 6 reaches a
    before b's control does. Refused at first; b's control then proves it — while tick 6 is
    open it is fused, and once a tick is fused without it its chain restarts there, so the
    next report is verified."""
    for late_by_a_tick in (False, True):
        fusion, controls, ex = make(sc, fusion_ids=("a", "b"))
        for k in range(6):
            tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids
                                 if w != "j4" or k < 4])
        own = controls[-1]
        peer = msgspec.structs.replace(own, fid="b", x=(own.x[0] + 0.25, own.x[1], own.x[2]))
        ex.hand_off("j4", 5, peer.x)
        k = 6
        fusion.on_measurement(ex.measurement(k).encode(), float(k))
        for w in sc.hypothesis_ids:
            send(fusion, ex.report(w, k), k + 0.01)
        assert fusion.stats.implausible == {"j4": 1}
        if late_by_a_tick:
            c = fusion.poll(k + 0.6)  # its deadline: fused without j4
            assert c is not None and "j4" not in c.alive
        fusion.on_peer_control(wire.fusion_control_key(V, "b"), peer.encode())
        if not late_by_a_tick:
            c = fusion.poll(k + 0.02)  # complete now
            assert c is not None and "j4" in c.alive
        c = tick(fusion, ex, k + 1, [ex.report(w, k + 1) for w in sc.hypothesis_ids])
        assert set(c.alive) == set(sc.hypothesis_ids), late_by_a_tick
        assert fusion.stats.implausible == {"j4": 1}


def test_the_offline_rules_quote_both_values_in_full_and_their_difference(
        sc: scenario.Scenario) -> None:
    """A u or ℓ off by less than a millionth is named with every digit (repr) and the
    difference, so a rejection at 1e-9 reads without guessing."""
    fusion, _, ex = make(sc)
    real = ex.report("j2", 0)
    assert fusion.check.problem(real, ex.psi_cmd) is None
    bad_u = msgspec.structs.replace(real, u=real.u + 1e-7)
    why = fusion.check.problem(bad_u, ex.psi_cmd)
    assert why is not None and repr(bad_u.u) in why, why
    assert "differs by 1e-07" in why, why
    bound = fusion.check.offline["j2"].bound[0]
    high = msgspec.structs.replace(real, loglik=bound + 1e-3)
    why = fusion.check.problem(high, ex.psi_cmd)
    assert why is not None and repr(high.loglik) in why and repr(bound) in why, why
    assert "by 0.001" in why, why


def test_a_replica_behind_its_peer_checks_a_restart_against_the_peers_state(
        sc: scenario.Scenario) -> None:
    """Lockstep: the plant ran on with replica b's controls while a fused nothing (a busy
    machine), and j4, restarted, handed off from b's x̂(8|8). a fuses ticks 6-15 afterwards:
    b's state of tick 8 is still an origin there although b's controls of ticks up to 15 came
    since (origins are kept by a's own progress), so j4's report of tick 9 is verified and j4
    is fused from tick 9 on."""
    fusion, controls, ex = make(sc, fusion_ids=("a", "b"))
    for k in range(6):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids if w != "j4" or k < 4])
    own, waits = controls[-1], fusion.stats.deadline_hits  # ticks 4 and 5 waited for j4
    for k in range(6, 16):
        fusion.on_measurement(ex.measurement(k).encode(), float(k))
        peer = msgspec.structs.replace(own, fid="b", k=k, x=(own.x[0] + 0.01 * k, *own.x[1:]))
        fusion.on_peer_control(wire.fusion_control_key(V, "b"), peer.encode())
        if k == 8:
            ex.hand_off("j4", 8, peer.x)
        for w in sc.hypothesis_ids:
            if w != "j4" or k > 8:
                send(fusion, ex.report(w, k), k + 0.01)
    fused = []
    while (c := fusion.poll(20.0)) is not None:
        fused.append(c)
    assert [c.k for c in fused] == list(range(6, 16))
    assert [c.k for c in fused if "j4" in c.alive] == list(range(9, 16))
    assert fusion.stats.implausible == {} and fusion.stats.deadline_hits == waits


def send_batch(fusion: Fusion, reps: list[wire.WorkerReport], now: float,
               key_id: str | None = None) -> None:
    """``reps`` as one worker process's batch (docs/protocol.md §6.3.1), packed with msgpack
    directly as an outsider would, on ``worker/<key_id>/reports``."""
    import msgpack

    ident = reps[0].wid if key_id is None else key_id
    payload = msgpack.packb({"v": wire.PROTOCOL_VERSION, "id": reps[0].wid,
                             "reports": [msgpack.unpackb(r.encode()) for r in reps]})
    fusion.on_batch(wire.worker_batch_key(V, ident), payload, now)


def test_a_batch_is_taken_entry_by_entry_as_reports_alone_are(sc: scenario.Scenario) -> None:
    """One replica gets the bank's reports as batches (j1+j2 and j3+j4), another the same
    reports alone: their controls are the same bytes. Beside them an outsider's batches —
    ahead of a tick's measurement, and after it — carry a drifting forgery of j2 (exact
    check), a j3 of another epoch, an id not in the bank, a j4 out of range, an entry of another
    run; a batch whose key names another id than its own is refused whole. Each bad entry is
    refused and counted by its own reason as the report alone would be, and no real report
    is pushed out or missed: the controls differ only in those counts."""
    alone, alone_controls, ex = make(sc)
    batched, batched_controls, _ = make(sc)
    for k in range(12):
        m = ex.measurement(k).encode()
        reps = [ex.report(w, k) for w in sc.hypothesis_ids]
        for fusion in (alone, batched):
            fusion.on_measurement(m, float(k))
        if k == 6:  # the outsider, before the real batches and after them
            real = reps[1]
            L = batched.check.offline["j2"].seq.gain(k)
            x = (real.x[0] + 1e-3, real.x[1], real.x[2])
            forged = msgspec.structs.replace(
                real, x=x, u=-float(L[0] * (x[0] - ex.psi_cmd) + L[1] * x[1] + L[2] * x[2]))
            junk = [forged, msgspec.structs.replace(reps[2], epoch=2),
                    msgspec.structs.replace(reps[0], wid="zz"),
                    msgspec.structs.replace(reps[3], u=1e7)]
            send_batch(batched, junk, k + 0.001)
            send_batch(batched, [msgspec.structs.replace(reps[0], run="other")], k + 0.002)
            send_batch(batched, reps[:2], k + 0.003, key_id="j3")  # the key names another id
        for rep in reps:
            send(alone, rep, k + 0.01)
        send_batch(batched, reps[:2], k + 0.01)
        send_batch(batched, reps[2:], k + 0.01)
        if k == 6:
            send_batch(batched, [forged], k + 0.011)
        for fusion in (alone, batched):
            c = fusion.poll(k + 0.02)
            assert c is not None and c.k == k and set(c.alive) == set(sc.hypothesis_ids), k
    def fused(c: wire.FusionControl) -> bytes:  # but the counts of the outsider's batches
        return msgspec.structs.replace(c, rejected=0, implausible={}).encode()

    assert [c.encode() for c in alone_controls] == [fused(c) for c in batched_controls]
    assert batched.stats.batches == 2 * 12 + 3 and alone.stats.batches == 0
    assert batched.stats.implausible == {"j2": 1} and not batched.quarantined
    assert batched.rejects.snapshot() == {"implausible": 1, "epoch": 1, "mismatch": 1,
                                         "range": 2, "run": 1}
    assert batched_controls[6].rejected == 6


def test_junk_batches_ahead_of_a_measurement_never_evict_the_real_report(
        sc: scenario.Scenario) -> None:
    """More batches than a worker's candidate slots, each with a junk j1 entry for tick k sent
    before z(k): the real batch after z(k) is fused whole (docs/protocol.md §8.1)."""
    fusion, _, ex = make(sc)
    for k in range(3):
        tick(fusion, ex, k, [ex.report(w, k) for w in sc.hypothesis_ids])
    k = 3
    real = [ex.report(w, k) for w in sc.hypothesis_ids]
    for i in range(Fusion.MAX_CANDIDATES + 8):
        send_batch(fusion, [msgspec.structs.replace(real[0], loglik=real[0].loglik - 1 - i)],
                   k - 0.5)
    fusion.on_measurement(ex.measurement(k).encode(), float(k))
    send_batch(fusion, real, k + 0.01)
    c = fusion.poll(k + 0.02)
    assert c is not None and c.k == k and set(c.alive) == set(sc.hypothesis_ids)
    assert fusion.stats.evicted == 8 and fusion.stats.implausible == {"j1": Fusion.MAX_CANDIDATES}


def test_the_security_profile_takes_no_batch(sc: scenario.Scenario, tmp_path) -> None:
    """With ``--secure`` every identity names one hypothesis and no one is granted the batch
    key (docs/security.md, "Batches of reports"): a replica refuses a batch whole
    (``admission``) and fuses nothing of it."""
    from pac.bus import MemoryNetwork
    from pac.fusion.service import FusionConfig
    from pac.runtime import LoopRef

    ex = ExactWorkers(sc, sc.J_nominal, u=square_wave, run=RUN)
    fusion = Fusion(FusionConfig(LoopRef(sc, RUN, secure=tmp_path), fid="a", deadline=0.5),
                    MemoryNetwork().bus())
    fusion.on_measurement(ex.measurement(0).encode(), 0.0)
    send_batch(fusion, [ex.report(w, 0) for w in sc.hypothesis_ids], 0.01)
    assert fusion.rejects.snapshot() == {"admission": 1} and fusion.stats.batches == 0
    assert not fusion.verified
