"""A bank that moves: hypotheses added and retired while the loop runs (docs/moving-bank.md).

The paper's bank is fixed; when the truth leaves it the posterior piles onto the edge
hypothesis and the controller runs on the wrong model for good. The moving-bank idea
(Maybeck and Hentz, a small bank re-centred as the posterior moves) keeps the bank's size and
moves its slots:

* a *leader* is the slot with the largest posterior p_i(k) (eq. 6), the first of equals;
  its *streak* counts the consecutive ticks it led with p_i(k) > ``threshold``;
* when the streak reaches the dwell (``dwell`` seconds, in ticks) the rule decides, once:
  a leader on an edge of the bank in a parameter of θ (the largest or smallest J of the bank,
  and for a 2-D grid the largest or smallest C; any model's parameters alike) gets a new
  hypothesis one geometric step beyond it in that parameter (J·step_J or J/step_J, likewise
  in C: :attr:`BankRule.steps`), within the limits (``J_min``..``J_max``, ``C_min``..
  ``C_max``: :attr:`BankRule.lower`, :attr:`BankRule.upper`); an interior leader, with
  ``refine``, gets one halfway (the geometric mean) toward its more probable neighbour in
  the first parameter (J) while their ratio exceeds ``refine_min_step``;
* the new hypothesis takes the place (the slot index) of the slot farthest from the leader
  (in geometric steps of every parameter), which retires. The streak restarts after every
  decision.

A move decided at tick k takes effect at tick k + 1: the retired slot leaves the posterior,
the newcomer enters it at the floor ε and the others share the rest
(:func:`pac.core.partition.enter_at_floor` at the slot's index); its filter starts from the
fused estimate x̂(k|k) and its own offline covariance P_θ(k|k), as a restarted worker does.

Everything here is pure and shared by the engine (vectorized over Monte Carlo runs:
:func:`update_streak`) and the fusion service (one run), so that a lockstep loop with a
moving bank equals the engine.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

from pac.core import Array, IntArray

#: Ids of the hypotheses a moving bank adds: m1, m2, ... in the order they are added.
ADDED_ID_PREFIX = "m"

MoveKind = Literal["extend", "refine"]


class HasTheta(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def theta(self) -> tuple[float, ...]: ...


@dataclass(frozen=True)
class BankRule:
    """The scenario's ``[bank]``: whether and how the bank moves (docs/scenarios.md). The
    rule works on θ's parameters in the model's order: ``steps``, ``lower`` and ``upper`` per
    parameter, for the paper's (J, C) filled in from ``step_J``, ``J_min``, ``J_max`` and
    their C counterparts when not given."""

    moving: bool = False
    threshold: float = 0.9
    dwell: float = 2.0  # s
    step_J: float = 1.5
    step_C: float = 1.5
    J_min: float = 0.0  # lb·ft²; the scenario fills in its defaults
    J_max: float = math.inf
    C_min: float = 0.0  # lb·ft²/s
    C_max: float = math.inf
    refine: bool = False
    refine_min_step: float = 1.05
    steps: tuple[float, ...] = ()
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        paper = {"steps": (self.step_J, self.step_C), "lower": (self.J_min, self.C_min),
                 "upper": (self.J_max, self.C_max)}
        for name, values in paper.items():
            if not getattr(self, name):
                object.__setattr__(self, name, values)

    def dwell_ticks(self, dt: float) -> int:
        """The dwell in ticks: ``dwell / dt`` rounded, at least 1."""
        return max(1, round(self.dwell / dt))


@dataclass(frozen=True, init=False)
class Slot:
    """A running hypothesis θ under its id: ``Slot(id, J, C)`` for the paper's θ = (J, C),
    ``Slot(id, theta=...)`` for another model's parameters in its order."""

    id: str
    theta: tuple[float, ...]

    def __init__(self, id: str, *values: float, theta: Sequence[float] | None = None
                 ) -> None:
        object.__setattr__(self, "id", id)
        object.__setattr__(self, "theta",
                           tuple(float(v) for v in (values if theta is None else theta)))

    @property
    def J(self) -> float:
        """The paper's J: θ's first parameter."""
        return self.theta[0]

    @property
    def C(self) -> float:
        """The paper's C: θ's second parameter."""
        return self.theta[1]

    def entry(self, parameters: Sequence[str] | None = None) -> dict[str, Any]:
        """The slot as ``summary["bank"]["moves"]`` lists it (docs/outputs.md): ``{"id", "J",
        "C"}`` for the paper's θ (``parameters`` None); for another model's, as its
        hypotheses are listed, J and C None and ``theta`` by name."""
        if parameters is None:
            return {"id": self.id, "J": self.J, "C": self.C}
        return {"id": self.id, "J": None, "C": None,
                "theta": dict(zip(parameters, self.theta, strict=True))}

    @classmethod
    def from_entry(cls, entry: Mapping[str, Any]) -> Slot:
        """The slot of an :meth:`entry`."""
        if "theta" in entry:
            return cls(str(entry["id"]), theta=list(entry["theta"].values()))
        return cls(str(entry["id"]), float(entry["J"]), float(entry["C"]))


@dataclass(frozen=True)
class Move:
    """A decision of tick ``k``: ``added`` takes slot ``index`` from ``retired`` at k + 1."""

    k: int
    index: int
    added: Slot
    retired: Slot
    kind: MoveKind

    @classmethod
    def from_entry(cls, entry: Mapping[str, Any]) -> Move:
        """The move of a ``summary["bank"]["moves"]`` entry (docs/outputs.md)."""
        return cls(k=int(entry["k"]), index=int(entry["index"]), kind=entry["kind"],
                   added=Slot.from_entry(entry["added"]),
                   retired=Slot.from_entry(entry["retired"]))


@dataclass(frozen=True)
class BankState:
    """The running bank and the rule's memory: what a fusion replica publishes and adopts."""

    slots: tuple[Slot, ...]
    leader: int = -1  # slot index of the streak, -1 for none
    streak: int = 0
    added: int = 0  # hypotheses added so far: the next is m<added + 1>

    @classmethod
    def initial(cls, hypotheses: Sequence[HasTheta]) -> BankState:
        return cls(slots=tuple(Slot(h.id, theta=h.theta) for h in hypotheses))

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.slots]


def update_streak(p: Array, leader: IntArray, streak: IntArray, threshold: float
                  ) -> tuple[IntArray, IntArray]:
    """The leaders and streaks after a tick's posterior ``p (..., N)``, from the previous
    ``leader (...)``, ``streak (...)``: batched over any leading axes (the engine's runs)."""
    now = np.argmax(p, axis=-1)
    held = np.take_along_axis(p, now[..., None], axis=-1)[..., 0] > threshold
    out = np.where(held, np.where(now == leader, streak + 1, 1), 0)
    return now.astype(np.int64), out.astype(np.int64)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9)


def _same_theta(a: Slot, b: Slot) -> bool:
    return len(a.theta) == len(b.theta) and all(
        _close(x, y) for x, y in zip(a.theta, b.theta, strict=True))


def _distance(a: Slot, b: Slot, rule: BankRule) -> float:
    """Distance of two hypotheses in geometric steps of every parameter."""
    return math.hypot(*(math.log(x / y) / math.log(step)
                        for x, y, step in zip(a.theta, b.theta, rule.steps, strict=True)))


def _beyond(value: float, values: list[float], step: float, lo: float, hi: float
            ) -> float | None:
    """One step beyond ``value`` if it is the largest or smallest of several ``values``
    (within [lo, hi]); ``value`` itself when it is neither (no move on that axis); None when
    the step would leave the limits."""
    if len({round(v, 9) for v in values}) < 2:
        return value  # one value on this axis (a 1-D grid in J): it does not move
    if _close(value, max(values)):
        out = value * step
    elif _close(value, min(values)):
        out = value / step
    else:
        return value
    return out if lo <= out <= hi else None


def propose(slots: Sequence[Slot], leader: int, p: Sequence[float], rule: BankRule,
            new_id: str) -> tuple[int, Slot, MoveKind] | None:
    """What the rule does for ``leader`` once its streak reached the dwell: (the index of the
    slot that retires, the newcomer, the kind of move), or None (leader interior without
    ``refine``, refined enough, or a step past the limits)."""
    lead = slots[leader]
    beyond = [_beyond(v, [s.theta[a] for s in slots], rule.steps[a], rule.lower[a],
                      rule.upper[a]) for a, v in enumerate(lead.theta)]
    if any(v is None for v in beyond):
        return None
    theta = [float(v) for v in beyond if v is not None]
    kind: MoveKind = "extend"
    if all(_close(v, w) for v, w in zip(theta, lead.theta, strict=True)):  # an interior leader
        if not rule.refine:
            return None
        kind = "refine"  # along the first parameter (J), among slots equal in the others
        J = lead.theta[0]
        nbrs = [i for i, s in enumerate(slots) if i != leader
                and all(_close(x, y) for x, y in zip(s.theta[1:], lead.theta[1:], strict=True))]
        below = [i for i in nbrs if slots[i].theta[0] < J]
        above = [i for i in nbrs if slots[i].theta[0] > J]
        near = [max(below, key=lambda i: slots[i].theta[0])] if below else []
        near += [min(above, key=lambda i: slots[i].theta[0])] if above else []
        if not near:
            return None
        nb = max(near, key=lambda i: (p[i], -i))
        ratio = max(slots[nb].theta[0], J) / min(slots[nb].theta[0], J)
        if ratio <= rule.refine_min_step:
            return None
        theta[0] = math.sqrt(slots[nb].theta[0] * J)
    added = Slot(new_id, theta=theta)
    if any(_same_theta(s, added) for s in slots):
        return None
    # farthest from the leader; of equals the least probable, then the last
    retired = max((i for i in range(len(slots)) if i != leader),
                  key=lambda i: (_distance(slots[i], lead, rule), -p[i], i))
    return retired, added, kind


def decide(state: BankState, k: int, p: Sequence[float], rule: BankRule, dt: float
           ) -> tuple[BankState, Move | None]:
    """One tick of the rule for one run: ``p`` the posterior p_i(k) over ``state.slots`` (in
    slot order; a slot without probability 0). Returns the state for tick k + 1 and the move
    decided at k, if any."""
    pa = np.asarray(p, dtype=float)
    leader, streak = update_streak(pa, np.array(state.leader), np.array(state.streak),
                                   rule.threshold)
    lead, run = int(leader), int(streak)
    if not rule.moving or run < rule.dwell_ticks(dt):
        return BankState(state.slots, lead, run, state.added), None
    return at_dwell(state, lead, k, pa.tolist(), rule)


def at_dwell(state: BankState, leader: int, k: int, p: Sequence[float], rule: BankRule
             ) -> tuple[BankState, Move | None]:
    """The decision once ``leader``'s streak reached the dwell (:func:`decide`; the engine
    calls it for the runs there): the state for k + 1, its streak restarted, and the move
    (:func:`propose`), if any."""
    proposal = propose(state.slots, leader, p, rule, f"{ADDED_ID_PREFIX}{state.added + 1}")
    if proposal is None:
        return BankState(state.slots, leader, 0, state.added), None
    index, added, kind = proposal
    slots = list(state.slots)
    move = Move(k=k, index=index, added=added, retired=slots[index], kind=kind)
    slots[index] = added
    return BankState(tuple(slots), leader, 0, state.added + 1), move


# ----------------------------------------------------------------------------- verification

#: Why a verifier refuses a published move (the keys of :attr:`MoveVerifier.refused`).
RefuseReason = Literal["replica", "id", "slot", "rate", "tick", "rule", "unverified"]

#: Ticks of a replica's published posterior a verifier keeps beyond the dwell.
KEPT_TICKS = 64

#: A move claimed on a window the verifier cannot replay (an incomplete or conflicting
#: posterior) waits this many ticks of its replica's posteriors past ``move.k`` for the other
#: live replicas to publish the same move.
AGREEMENT_TICKS = 3

#: Replicas a verifier told no replica set follows (the first fids whose posteriors come).
MAX_REPLICAS = 16

#: Claims a verifier keeps undecided at once; one more is refused (``rate``).
MAX_CLAIMS = 8


def same_move(a: Move, b: Move) -> bool:
    """Whether two moves are one decision (tick, slot, kind, the added and retired θ)."""
    return (a.k == b.k and a.index == b.index and a.kind == b.kind
            and a.added.id == b.added.id and a.retired.id == b.retired.id
            and _same_theta(a.added, b.added) and _same_theta(a.retired, b.retired))


def replay(slots: Sequence[Slot], added: int, posteriors: Sequence[Sequence[float]], k: int,
           rule: BankRule, dt: float) -> tuple[BankState, Move | None]:
    """The rule over the posteriors of the ticks ``k − len(posteriors) + 1 .. k`` (slot order),
    from a bank with no streak: what a replica that runs :func:`decide` on those posteriors
    holds after tick ``k`` and the move it decides there, if any. Over the dwell's window it
    is the decision of ``k`` (a streak that reached the dwell restarts, so a move's streak
    spans exactly the dwell)."""
    state = BankState(tuple(slots), added=added)
    move = None
    for j, p in enumerate(posteriors, start=k - len(posteriors) + 1):
        state, move = decide(state, j, p, rule, dt)
    return state, move


Action = Literal["start", "confirm", "undo"]


class MoveVerifier:
    """Which of the moves the run's replicas publish to carry out (docs/security.md, "Forged
    bank moves").

    It follows each replica's published posteriors (its controls' p(k), ``posterior``) and
    the moves it claims (its Bank's ``move``), and verifies a claim of tick k against its own
    bank (the moves it accepted, from the scenario's): the added id is the next
    ``m<added + 1>`` and not in the bank, the retired slot is the bank's slot ``index``, the
    claim comes at least a dwell after the previous move (the rule's own rate), and the rule
    :func:`replay`-ed on that replica's posteriors of the dwell's window decides exactly that
    move. The posterior of k itself comes last: in lockstep the replica holds the control of
    k until the newcomer is up (docs/protocol.md §6.9). So a claim whose window up to k − 1
    shows the leader's streak one tick short of the dwell and the move the rule makes from it
    is ``start``-ed (start the newcomer), then ``confirm``-ed (retire the retired worker) or
    ``undo``-ne (stop the newcomer) on the posterior of k. A window the verifier cannot replay
    (a hypothesis missing from a posterior: a held or late worker; two different posteriors of
    one tick) is accepted only if every live replica (one that published a posterior in the
    window) claims the same move. Everything refused is counted in :attr:`refused` by reason.
    """

    def __init__(self, initial: Sequence[HasTheta], rule: BankRule, dt: float,
                 replicas: Sequence[str] | None) -> None:
        self.rule, self.dt = rule, dt
        self.dwell = rule.dwell_ticks(dt)
        self.open = replicas is None  # any fid is a replica, up to MAX_REPLICAS of them
        self.replicas = tuple(replicas or ())
        self.bank = BankState.initial(initial)
        self.last_k: int | None = None  # tick of the last move started
        self.started: Move | None = None  # a move started, awaiting the posterior of its tick
        self.accepted: list[Move] = []
        self.refused: dict[str, int] = {}
        self._posteriors: dict[str, dict[int, dict[str, float] | None]] = {
            f: {} for f in self.replicas}  # fid -> k -> p (None: conflicting copies)
        self._claims: list[tuple[str, Move]] = []  # (fid, move) claimed, not yet decided

    def posterior(self, fid: str, k: int, p: Mapping[str, float]) -> None:
        """A replica's published posterior p(k) (a control's ``posterior``)."""
        if self.open and fid not in self.replicas and len(self.replicas) < MAX_REPLICAS:
            self.replicas += (fid,)
            self._posteriors[fid] = {}
        store = self._posteriors.get(fid)
        if store is None:
            return
        post = dict(p)
        if k in store and store[k] != post:
            store[k] = None  # two different posteriors of one tick: that tick is not replayed
        else:
            store.setdefault(k, post)
        while len(store) > self.dwell + KEPT_TICKS:
            del store[min(store)]

    def claim(self, fid: str, move: Move) -> RefuseReason | None:
        """A replica's published move: refused at once (the reason, counted) or kept for
        :meth:`step` (None; a copy of a move already taken is dropped silently)."""
        if fid not in self.replicas:
            return self._refuse("replica")
        if self._taken(move) or (fid, move) in self._claims:
            return None  # the move in force, repeated or from another replica
        if self.started is not None:
            return self._refuse("rate")  # one move at a time
        ids = self.bank.ids
        if move.added.id != f"{ADDED_ID_PREFIX}{self.bank.added + 1}" or move.added.id in ids:
            return self._refuse("id")
        if not (0 <= move.index < len(ids) and ids[move.index] == move.retired.id
                and _same_theta(self.bank.slots[move.index], move.retired)):
            return self._refuse("slot")
        if len(self._claims) >= MAX_CLAIMS or (self.last_k is not None
                                               and move.k < self.last_k + self.dwell):
            return self._refuse("rate")
        if move.k < self.dwell - 1:
            return self._refuse("rule")
        newest = max(self._posteriors[fid], default=-1)
        if move.k > newest + self.dwell:
            # a claim of tick k follows its replica's posterior of k − 1: one further ahead
            # than a dwell would wait, holding a place among the claims
            return self._refuse("tick")
        self._claims.append((fid, move))
        return None

    def step(self) -> list[tuple[Action, Move]]:
        """What to do now about the started move and the claims, in order."""
        out: list[tuple[Action, Move]] = []
        if self.started is not None:
            verdict = self._verdict(self.started, full=True)
            if verdict == "confirm":
                out.append(("confirm", self._accept(self.started)))
            elif verdict == "refuse":
                out.append(("undo", self._undo(self.started)))
        for fid, move in list(self._claims):
            if self._taken(move):
                self._claims.remove((fid, move))
                continue
            if self.started is not None:
                continue  # one move at a time: decided once the started one is
            verdict = self._verdict(move, full=False, fid=fid)
            if verdict == "wait":
                continue
            self._claims.remove((fid, move))
            if verdict == "refuse":
                continue
            self.started, self.last_k = move, move.k
            out.append(("start", move))
            if verdict == "confirm":
                out.append(("confirm", self._accept(move)))
        return out

    def _taken(self, move: Move) -> bool:
        """Whether ``move`` is the started or the last accepted move."""
        return any(m is not None and same_move(move, m)
                   for m in (self.started, self.accepted[-1] if self.accepted else None))

    def _verdict(self, move: Move, *, full: bool, fid: str | None = None
                 ) -> Literal["wait", "start", "confirm", "refuse"]:
        """Replay the rule for ``move``: a claim on its replica ``fid``'s posteriors up to
        ``move.k`` (``start`` on those up to k − 1 alone), a started move (``full``) on any
        replica's up to ``move.k``."""
        ids = self.bank.ids
        window = range(move.k - self.dwell + 1, move.k + 1)
        for f in [fid] if fid is not None else self.replicas:
            ps = [self._posteriors[f].get(j) for j in window]
            if not all(self._complete(p) for p in ps[:-1]):
                continue
            rows = [[p[i] for i in ids] for p in ps[:-1] if p is not None]
            last = ps[-1]
            if last is not None and self._complete(last):  # the decision of k itself
                _, mv = replay(self.bank.slots, self.bank.added, [*rows, [last[i] for i in ids]],
                               move.k, self.rule, self.dt)
                return "confirm" if mv is not None and same_move(mv, move) else self._no("rule")
            if full or last is not None:
                continue
            # up to k − 1: the leader's streak one tick short of the dwell, and its move
            st, _ = replay(self.bank.slots, self.bank.added, rows, move.k - 1, self.rule,
                           self.dt)
            if self.dwell > 1 and st.streak != self.dwell - 1:
                return self._no("rule")
            before = self._last(f, move.k)
            leader = st.leader if self.dwell > 1 else int(np.argmax(before))
            _, mv = at_dwell(st, leader, move.k, before, self.rule)
            return "start" if mv is not None and same_move(mv, move) else self._no("rule")
        newest = max((max(self._posteriors[f], default=-1) for f in self.replicas), default=-1)
        if full:  # its tick came with no replayable posterior (a held worker): phase 1 stands
            return "confirm" if newest >= move.k + AGREEMENT_TICKS else "wait"
        live = [f for f in self.replicas if any(j in self._posteriors[f] for j in window)]
        if live and all(any(g == f and same_move(m, move) for g, m in self._claims)
                        for f in live):
            return "confirm"  # not replayable, but every live replica claims it
        return self._no("unverified") if newest >= move.k + AGREEMENT_TICKS else "wait"

    def _complete(self, p: dict[str, float] | None) -> bool:
        """Whether a stored posterior is one the rule can be replayed on: over every slot."""
        return p is not None and set(p) == set(self.bank.ids)

    def _last(self, fid: str, k: int) -> list[float]:
        """``fid``'s posterior of tick k − 1 in slot order (uniform without one)."""
        p = self._posteriors[fid].get(k - 1)
        ids = self.bank.ids
        if p is None or not self._complete(p):
            return [1 / len(ids)] * len(ids)
        return [p[i] for i in ids]

    def _no(self, reason: RefuseReason) -> Literal["refuse"]:
        self._refuse(reason)
        return "refuse"

    def _refuse(self, reason: RefuseReason) -> RefuseReason:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        return reason

    def _accept(self, move: Move) -> Move:
        slots = list(self.bank.slots)
        slots[move.index] = move.added
        self.bank = BankState(tuple(slots), added=self.bank.added + 1)
        self.accepted.append(move)
        self.started = None
        return move

    def _undo(self, move: Move) -> Move:
        self.started = None
        self.last_k = self.accepted[-1].k if self.accepted else None
        return move
