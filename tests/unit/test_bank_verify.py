"""Bank moves verified: :class:`pac.core.moving.MoveVerifier` (the rule replayed on the
posteriors a replica publishes) and :class:`pac.deploy.bank.BankFollower` acting only on what
it verifies, over the in-memory bus.

References: the moving-bank rule ``pac.core.moving.decide`` run by the in-process engine
(``pac.engine.simulate``, sim3 shortened to 3 s, seed 6: one move at tick 15, j4 → m1 =
J0/1.8 in slot 3, read from its ``summary["bank"]``), whose per-slot posterior is the
posterior every replica publishes in a fault-free lockstep loop (docs/moving-bank.md); and
the fusion service's own Bank and controls (``pac.fusion.service.Fusion``) for the follower.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import messages
import numpy as np
import pytest

from pac import wire
from pac.bus import MemoryNetwork
from pac.core import moving, scenario
from pac.deploy.bank import BankFollower
from pac.deploy.supervisor import ProcessSpec
from pac.engine.simulate import simulate
from pac.plant.service import TrajectoryRecorder, read_record

RUN = "r1"
FIDS = ("a", "b")


@functools.cache
def engine() -> tuple[scenario.Scenario, list[dict[str, float]], moving.Move]:
    """sim3 over 3 s, seed 6: the posterior of each tick by slot id, and its one move."""
    sc = scenario.load("sim3").with_duration(3.0)
    sim = simulate(sc, mc=1, seed=6, compare=False)
    (m,) = sim.summary["bank"]["moves"]
    move = moving.Move.from_entry(m)
    ids = list(sc.hypothesis_ids)
    out = []
    for k, p in enumerate(np.asarray(sim["posterior"])[0]):
        if k == move.k + 1:
            ids[move.index] = move.added.id
        out.append(dict(zip(ids, map(float, p), strict=True)))
    return sc, out, move


def verifier(upto: int, fids: tuple[str, ...] = FIDS) -> moving.MoveVerifier:
    """A verifier that has the posteriors of ticks 0 .. upto − 1 of every replica in ``fids``."""
    sc, post, _ = engine()
    v = moving.MoveVerifier(sc.hypotheses, sc.bank, sc.dt, FIDS)
    for k in range(upto):
        for f in fids:
            v.posterior(f, k, post[k])
    return v


def forged(move: moving.Move, **kw: Any) -> moving.Move:
    fields = {"k": move.k, "index": move.index, "kind": move.kind, "added": move.added,
              "retired": move.retired, **kw}
    return moving.Move(**fields)


def test_the_rules_move_is_started_on_the_window_then_confirmed_on_its_tick() -> None:
    _, post, move = engine()
    assert (move.k, move.index, move.added.id, move.retired.id) == (15, 3, "m1", "j4")
    v = verifier(move.k)  # the control of k is held until the newcomer is up
    assert v.claim("a", move) is None
    assert v.step() == [("start", move)]
    assert v.claim("b", move) is None and v.step() == []  # b's copy: the same move
    for f in FIDS:
        v.posterior(f, move.k, post[move.k])
    assert v.step() == [("confirm", move)]
    assert v.bank.ids == ["j1", "j2", "j3", "m1"] and v.refused == {}
    assert v.claim("a", move) is None and v.step() == []  # repeated every 10 ticks


def test_a_claim_with_its_whole_window_in_is_started_and_confirmed_at_once() -> None:
    _, _, move = engine()
    v = verifier(move.k + 1)
    v.claim("b", move)
    assert v.step() == [("start", move), ("confirm", move)]


def test_forged_moves_are_refused_by_reason() -> None:
    sc, _, move = engine()
    j1 = moving.Slot("j1", sc.hypotheses[0].J, sc.hypotheses[0].C)
    v = verifier(move.k)
    cases = [
        ("rule", forged(move, k=8)),  # before the leader's streak reached the dwell
        ("rule", forged(move, index=0, retired=j1)),  # the true worker retired
        ("rule", forged(move, added=moving.Slot("m1", 5000.0, 150.0))),  # another θ
        ("id", forged(move, added=moving.Slot("x9", 5000.0, 150.0))),  # an unknown id
        ("id", forged(move, added=moving.Slot("j2", 5000.0, 150.0))),  # an id that exists
        ("id", forged(move, added=moving.Slot("m7", 5000.0, 150.0))),  # not the next m<n>
        ("slot", forged(move, retired=moving.Slot("j9", 1.0, 150.0))),  # not in the bank
        ("slot", forged(move, index=2)),  # j4 is not slot 2
        ("replica", move),  # from a replica the run does not have (below: "evil")
    ]
    for reason, mv in cases:
        got = v.claim("evil" if reason == "replica" else "a", mv)
        got = got or ("rule" if v.step() == [] and v.refused.get("rule") else None)
        assert got == reason, mv
    assert v.started is None and v.bank.ids == list(sc.hypothesis_ids)
    assert v.claim("a", move) is None and v.step() == [("start", move)]  # the real one passes


def test_ten_moves_in_a_row_start_at_most_one() -> None:
    _, _, move = engine()
    v = verifier(move.k)
    started = []
    for n in range(1, 11):
        v.claim("a", forged(move, k=move.k + n - 1,
                            added=moving.Slot(f"m{n}", 700.0 + n, 150.0)))
        started += v.step()
    assert started == [] and sum(v.refused.values()) == 10
    assert v.refused == {"rule": 1, "id": 9}


def test_moves_come_at_most_once_a_dwell() -> None:
    """The rule restarts the streak after a move: the next comes a dwell later at the
    earliest; one sooner is refused (``rate``), and so is one while a move is started."""
    _, post, move = engine()
    v = verifier(move.k)
    v.claim("a", move)
    v.step()
    nxt = moving.Move(k=move.k + 3, index=0, kind="extend",
                      added=moving.Slot("m2", 800.0, 150.0), retired=moving.Slot("j1", 2560.0,
                                                                                  150.0))
    assert v.claim("a", nxt) == "rate"  # m1 is started, not yet confirmed
    for f in FIDS:
        v.posterior(f, move.k, post[move.k])
    v.step()
    assert v.claim("a", nxt) == "rate"  # 3 ticks after the move, dwell 10
    assert v.refused == {"rate": 2}


def test_a_started_move_the_posterior_of_its_tick_contradicts_is_undone() -> None:
    _, post, move = engine()
    v = verifier(move.k)
    v.claim("a", move)
    assert v.step() == [("start", move)]
    flat = {i: 0.25 for i in post[move.k]}  # no leader above the threshold at k
    v.posterior("a", move.k, flat)
    assert v.step() == [("undo", move)]
    assert v.refused == {"rule": 1} and v.started is None and "m1" not in v.bank.ids


def test_a_window_it_cannot_replay_needs_every_live_replica_to_claim_the_move() -> None:
    """A hypothesis missing from a posterior (a held worker) leaves the rule unreplayable:
    the move is taken when both live replicas publish it, refused when one alone does."""
    sc, post, move = engine()
    for both in (True, False):
        v = moving.MoveVerifier(sc.hypotheses, sc.bank, sc.dt, FIDS)
        for k in range(move.k + 1):
            p = {i: x for i, x in post[k].items() if not (k == 12 and i == "j2")}
            for f in FIDS:
                v.posterior(f, k, p)
        v.claim("a", move)
        assert v.step() == []  # waits for b
        if both:
            v.claim("b", move)
            assert v.step() == [("start", move), ("confirm", move)]
        else:
            for k in range(move.k + 1, move.k + 1 + moving.AGREEMENT_TICKS):
                for f in FIDS:
                    v.posterior(f, k, post[k])
            assert v.step() == [] and v.refused == {"unverified": 1}


def test_two_different_posteriors_of_one_tick_are_not_replayed() -> None:
    _, post, move = engine()
    v = verifier(move.k)
    v.posterior("a", 10, {i: 0.25 for i in post[10]})  # a forged control of a's tick 10
    v.claim("a", move)
    assert v.step() == []  # a's window has a conflicting tick: b must claim it too
    v.claim("b", move)
    assert v.step() == [("start", move), ("confirm", move)]


class StubSupervisor:
    """What the follower asks of a supervisor, recorded: ``add`` and ``retire`` by name."""

    def __init__(self, names: list[str]) -> None:
        self._names, self.calls = list(names), list[tuple[str, str]]()

    def names(self) -> list[str]:
        return list(self._names)

    def add(self, spec: ProcessSpec, timeout: float = 5.0) -> int:
        if spec.name in self._names:
            raise ValueError(f"Supervisor: a process named {spec.name!r} exists")
        self._names.append(spec.name)
        self.calls.append(("add", spec.name))
        return 1000 + len(self._names)

    def retire(self, name: str, timeout: float = 5.0) -> int:
        self.calls.append(("retire", name))
        return 1


@pytest.mark.parametrize("forge_first", [True, False])
def test_follower_over_the_bus_acts_on_the_replicas_move_and_on_no_forgery(
        forge_first: bool) -> None:
    """Replicas' controls and Banks and an outsider's forged Banks (retire the true worker j1;
    an id that exists; an unknown id; key fid ≠ payload fid; ten moves in a row), before or
    while the real move is under way, on one in-memory mesh: the follower starts m1 and
    retires j4 once (the rule's move) and nothing else; every forgery is counted."""
    sc, post, move = engine()
    net = MemoryNetwork()
    sup = StubSupervisor([f"worker-{w}" for w in sc.hypothesis_ids])
    follower = BankFollower(sc, RUN, list(FIDS), sup,  # type: ignore[arg-type]
                            lambda added, k, _index: ProcessSpec(f"worker-{added.id}",
                                                                     ("true",)))
    with net.bus() as hub, net.bus() as replica, net.bus() as outsider:
        hub.subscribe(wire.fusion_banks_expr(), follower.on_bank)
        hub.subscribe(wire.fusion_controls_expr(), follower.on_control)

        def control(fid: str, k: int) -> None:
            replica.publish(wire.fusion_control_key("auv0", fid), messages.control(
                k, 0.0, fid=fid, run=RUN, posterior=post[k], x=(0.0, 0.0, 0.0)))

        def bank(key_fid: str, fid: str, mv: moving.Move) -> bytes:
            ids = [s.id for s in sc.hypotheses]  # the slots: not what the follower reads
            return wire.Bank(run=RUN, epoch=1, k=mv.k + 1, fid=fid, slots=tuple(
                wire.BankSlot(id=i, theta={"J": 1000.0 + n, "C": 150.0})
                for n, i in enumerate(ids)),
                leader=0, streak=0, added=1, move=wire.bank_move(mv, ("J", "C"))).encode()

        j1 = moving.Slot("j1", sc.hypotheses[0].J, sc.hypotheses[0].C)
        forgeries = [("a", "a", forged(move, index=0, retired=j1)),
                     ("a", "a", forged(move, added=moving.Slot("j2", 800.0, 150.0))),
                     ("a", "a", forged(move, added=moving.Slot("x1", 800.0, 150.0))),
                     ("a", "b", move),  # key fid ≠ payload fid
                     *[("b", "b", forged(move, k=move.k - 5 + n,
                                         added=moving.Slot(f"m{n}", 700.0 + n, 150.0)))
                       for n in range(1, 11)]]

        def forge() -> None:
            for key_fid, fid, mv in forgeries:
                outsider.publish(wire.fusion_bank_key("auv0", key_fid), bank(key_fid, fid, mv))
            follower.follow()

        for k in range(move.k):
            for f in FIDS:
                control(f, k)
        if forge_first:
            forge()
        for f in FIDS:
            replica.publish(wire.fusion_bank_key("auv0", f), bank(f, f, move))
        follower.follow()
        assert sup.calls == [("add", "worker-m1")]  # started; j4 kept until k's posterior
        if not forge_first:
            forge()
        for f in FIDS:
            control(f, move.k)
        follower.follow()
        assert sup.calls == [("add", "worker-m1"), ("retire", "worker-j4")]
        # before the real move: each forgery for its own flaw; while it is started: one move
        # at a time (rate); the key ≠ payload fid by the wire's decoding (mismatch)
        assert set(follower.refused) == ({"mismatch", "rule", "id"} if forge_first
                                         else {"mismatch", "rate"})
        assert sum(follower.refused.values()) == len(forgeries)


def test_the_plants_record_leaves_out_a_control_over_a_bank_it_did_not_verify(
        tmp_path: Path) -> None:
    """A moving bank's record holds the slots of the verified moves; a control naming an id
    outside them (a move the plant refused) leaves its tick's posterior NaN, not the record
    lost."""
    sc, post, _ = engine()
    rec = TrajectoryRecorder(sc, tmp_path / "record.msgpack")
    for k in range(3):
        p = post[k] if k != 1 else {"m9": 1.0}
        c = messages.fusion_control(k, 0.0, run=RUN, posterior=p, x=(0.0, 0.0, 0.0))
        rec.add(k, 0.1 * k, (0.0,), 0.0, np.zeros(3), 2560.0, c, 0.0, None, 0.0)
    rec.close(np.zeros(3))
    arrays = read_record(tmp_path / "record.msgpack").arrays
    assert np.isnan(arrays["posterior"][1]).all()
    np.testing.assert_array_equal(arrays["posterior"][2], [post[2][i] for i in sc.hypothesis_ids])


def test_claims_far_ahead_or_too_many_at_once_are_refused() -> None:
    """A claim more than a dwell past its replica's newest posterior is refused (``tick``);
    of claims that wait for their window at most MAX_CLAIMS are kept (``rate``)."""
    _, _, move = engine()
    v = verifier(move.k - 5)  # the newest posterior is of tick 9
    assert v.claim("a", forged(move, k=9 + v.dwell + 1)) == "tick"
    for n in range(moving.MAX_CLAIMS):
        assert v.claim("a" if n % 2 else "b", forged(move, k=10 + n)) is None
    assert v.claim("a", forged(move, k=18)) == "rate"
    assert v.refused == {"tick": 1, "rate": 1}


def test_a_worker_missing_from_the_posterior_of_the_moves_tick_confirms_it_later() -> None:
    """A worker killed at the move's tick k leaves the posterior of k without it: the started
    move is confirmed on the window up to k − 1 once its replicas are AGREEMENT_TICKS past
    k, never replayed on the incomplete tick (nor raising on it)."""
    _, post, move = engine()
    v = verifier(move.k)
    v.claim("a", move)
    assert v.step() == [("start", move)]
    without_j2 = {i: p for i, p in post[move.k].items() if i != "j2"}
    for k in range(move.k, move.k + moving.AGREEMENT_TICKS):
        for f in FIDS:
            v.posterior(f, k, without_j2)
        assert v.step() == []
    for f in FIDS:
        v.posterior(f, move.k + moving.AGREEMENT_TICKS, without_j2)
    assert v.step() == [("confirm", move)] and v.refused == {}
