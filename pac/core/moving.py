"""A bank that moves: hypotheses added and retired while the loop runs (docs/moving-bank.md).

The paper's bank is fixed; when the truth leaves it the posterior piles onto the edge
hypothesis and the controller runs on the wrong model for good. The moving-bank idea
(Maybeck and Hentz, a small bank re-centred as the posterior moves) keeps the bank's size and
moves its slots:

* a *leader* is the slot with the largest posterior p_i(k) (eq. 6), the first of equals;
  its *streak* counts the consecutive ticks it led with p_i(k) > ``threshold``;
* when the streak reaches the dwell (``dwell`` seconds, in ticks) the rule decides, once:
  a leader on an edge of the bank (the largest or smallest J of the bank, and for a 2-D grid
  the largest or smallest C) gets a new hypothesis one geometric step beyond it
  (J·step_J or J/step_J, likewise in C), within the limits ``J_min``..``J_max``,
  ``C_min``..``C_max``; an interior leader, with ``refine``, gets one halfway (the geometric
  mean) toward its more probable J neighbour while their ratio exceeds ``refine_min_step``;
* the new hypothesis takes the place (the slot index) of the slot farthest from the leader
  (in steps of log J and log C), which retires. The streak restarts after every decision.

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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Ids of the hypotheses a moving bank adds: m1, m2, ... in the order they are added.
ADDED_ID_PREFIX = "m"

MoveKind = Literal["extend", "refine"]


class HasTheta(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def J(self) -> float: ...
    @property
    def C(self) -> float: ...


@dataclass(frozen=True)
class BankRule:
    """The scenario's ``[bank]``: whether and how the bank moves (docs/scenarios.md)."""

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

    def dwell_ticks(self, dt: float) -> int:
        """The dwell in ticks: ``dwell / dt`` rounded, at least 1."""
        return max(1, round(self.dwell / dt))


@dataclass(frozen=True)
class Slot:
    """A running hypothesis θ = (J, C) under its id."""

    id: str
    J: float
    C: float


@dataclass(frozen=True)
class Move:
    """A decision of tick ``k``: ``added`` takes slot ``index`` from ``retired`` at k + 1."""

    k: int
    index: int
    added: Slot
    retired: Slot
    kind: MoveKind


@dataclass(frozen=True)
class BankState:
    """The running bank and the rule's memory: what a fusion replica publishes and adopts."""

    slots: tuple[Slot, ...]
    leader: int = -1  # slot index of the streak, -1 for none
    streak: int = 0
    added: int = 0  # hypotheses added so far: the next is m<added + 1>

    @classmethod
    def initial(cls, hypotheses: Sequence[HasTheta]) -> BankState:
        return cls(slots=tuple(Slot(h.id, float(h.J), float(h.C)) for h in hypotheses))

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


def _distance(a: Slot, b: Slot, rule: BankRule) -> float:
    """Distance of two hypotheses in geometric steps of J and C."""
    dj = math.log(a.J / b.J) / math.log(rule.step_J)
    dc = math.log(a.C / b.C) / math.log(rule.step_C)
    return math.hypot(dj, dc)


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
    Js, Cs = [s.J for s in slots], [s.C for s in slots]
    J_new = _beyond(lead.J, Js, rule.step_J, rule.J_min, rule.J_max)
    C_new = _beyond(lead.C, Cs, rule.step_C, rule.C_min, rule.C_max)
    if J_new is None or C_new is None:
        return None
    kind: MoveKind = "extend"
    if _close(J_new, lead.J) and _close(C_new, lead.C):  # an interior leader
        if not rule.refine:
            return None
        kind = "refine"
        nbrs = [i for i, s in enumerate(slots) if i != leader and _close(s.C, lead.C)]
        below = [i for i in nbrs if slots[i].J < lead.J]
        above = [i for i in nbrs if slots[i].J > lead.J]
        near = [max(below, key=lambda i: slots[i].J)] if below else []
        near += [min(above, key=lambda i: slots[i].J)] if above else []
        if not near:
            return None
        nb = max(near, key=lambda i: (p[i], -i))
        ratio = max(slots[nb].J, lead.J) / min(slots[nb].J, lead.J)
        if ratio <= rule.refine_min_step:
            return None
        J_new = math.sqrt(slots[nb].J * lead.J)
    added = Slot(new_id, J_new, C_new)
    if any(_close(s.J, added.J) and _close(s.C, added.C) for s in slots):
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
