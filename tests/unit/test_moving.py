"""Properties of the moving-bank rule (pac.core.moving) and the validation of ``[bank]``.

References: the rule as docs/moving-bank.md and pac/core/moving.py's module docstring state
it (leader, streak, dwell, a step beyond an edge leader within the limits, a geometric-mean
refinement of an interior one, the farthest slot retires), and the conventions every part
keeps (the newcomer takes the retired slot's index, ids m1, m2, ...; docs/moving-bank.md).
The properties are checked on generated banks and posteriors (hypothesis); the expected
values are computed here from the statement, not from the module's helpers.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import DELETE
from hypothesis import given, settings
from hypothesis import strategies as st

from pac.core import moving, scenario
from pac.core.moving import BankRule, BankState, Slot

DT = 0.1
J0, C0 = 2560.0, 150.0


# ---------------------------------------------------------------- strategies


@st.composite
def banks(draw: st.DrawFn, grid_C: bool | None = None) -> list[Slot]:
    """A bank of 2..6 distinct θ: J0 times distinct powers of 1.3 (a 1-D grid in J) or, with
    ``grid_C``, a J × C grid of 2 × 2 or 3 × 2."""
    two_d = draw(st.booleans()) if grid_C is None else grid_C
    if two_d:
        nJ = draw(st.integers(2, 3))
        Js = [J0 * 1.3 ** e for e in sorted(draw(st.lists(st.integers(-4, 6), min_size=nJ,
                                                          max_size=nJ, unique=True)))]
        Cs = [C0 * 1.2 ** e for e in sorted(draw(st.lists(st.integers(-3, 3), min_size=2,
                                                          max_size=2, unique=True)))]
        pairs = [(j, c) for c in Cs for j in Js]
    else:
        n = draw(st.integers(2, 6))
        exps = draw(st.lists(st.integers(-6, 8), min_size=n, max_size=n, unique=True))
        pairs = [(J0 * 1.3 ** e, C0) for e in exps]  # any order: slot order is not J order
    return [Slot(f"h{i}", j, c) for i, (j, c) in enumerate(pairs)]


@st.composite
def rules(draw: st.DrawFn) -> BankRule:
    return BankRule(
        moving=True,
        threshold=draw(st.sampled_from([0.5, 0.8, 0.9, 0.95])),
        dwell=draw(st.sampled_from([0.1, 0.3, 1.0, 2.0])),
        step_J=draw(st.sampled_from([1.2, 1.5, 2.0])),
        step_C=draw(st.sampled_from([1.2, 1.5])),
        J_min=draw(st.sampled_from([J0 / 10, J0 / 50])),
        J_max=draw(st.sampled_from([10 * J0, 50 * J0, 200 * J0])),
        C_min=C0 / 10, C_max=10 * C0,
        refine=draw(st.booleans()),
        refine_min_step=draw(st.sampled_from([1.01, 1.05, 1.2])),
    )


def peaked(n: int, leader: int, mass: float) -> list[float]:
    """A posterior with ``mass`` on ``leader`` and the rest shared unevenly by the others."""
    rest = [float(i + 1) for i in range(n - 1)]
    others = [(1.0 - mass) * r / sum(rest) for r in rest]
    return [*others[:leader], mass, *others[leader:]]


def ready(slots: list[Slot], leader: int, rule: BankRule) -> BankState:
    """The state one tick before the leader's streak reaches the dwell."""
    return BankState(tuple(slots), leader, rule.dwell_ticks(DT) - 1, 0)


def log_distance(a: Slot, b: Slot, rule: BankRule) -> float:
    return math.hypot(math.log(a.J / b.J) / math.log(rule.step_J),
                      math.log(a.C / b.C) / math.log(rule.step_C))


def on_edge(values: list[float], v: float) -> int:
    """+1 the largest of several distinct values, −1 the smallest, 0 otherwise (or one value)."""
    if len({round(x, 6) for x in values}) < 2:
        return 0
    return 1 if math.isclose(v, max(values)) else -1 if math.isclose(v, min(values)) else 0


# ---------------------------------------------------------------- a decision


@settings(max_examples=300, deadline=None)
@given(slots=banks(), rule=rules(), data=st.data())
def test_a_decision_keeps_the_bank_size_and_distinct_thetas_and_names_the_newcomer(
        slots: list[Slot], rule: BankRule, data: st.DataObject) -> None:
    lead = data.draw(st.integers(0, len(slots) - 1))
    added_before = data.draw(st.integers(0, 5))
    state = BankState(tuple(slots), lead, rule.dwell_ticks(DT) - 1, added_before)
    p = peaked(len(slots), lead, 0.97)
    after, move = moving.decide(state, 7, p, rule, DT)
    assert len(after.slots) == len(slots)
    thetas = {(round(s.J, 6), round(s.C, 6)) for s in after.slots}
    assert len(thetas) == len(slots)  # no duplicate θ
    assert after.streak == 0 and after.leader == lead  # the streak restarts after a decision
    if move is None:
        assert after.slots == state.slots and after.added == added_before
        return
    assert move.k == 7
    assert move.added.id == f"m{added_before + 1}" and after.added == added_before + 1
    assert move.retired == slots[move.index] and after.slots[move.index] == move.added
    assert move.index != lead
    assert [s for i, s in enumerate(after.slots) if i != move.index] == \
        [s for i, s in enumerate(slots) if i != move.index]  # slot order stable


@settings(max_examples=300, deadline=None)
@given(slots=banks(), rule=rules(), data=st.data())
def test_a_move_goes_toward_the_mass_within_the_limits(
        slots: list[Slot], rule: BankRule, data: st.DataObject) -> None:
    lead = data.draw(st.integers(0, len(slots) - 1))
    p = peaked(len(slots), lead, 0.97)
    _, move = moving.decide(ready(slots, lead, rule), 0, p, rule, DT)
    L = slots[lead]
    Js, Cs = [s.J for s in slots], [s.C for s in slots]
    eJ, eC = on_edge(Js, L.J), on_edge(Cs, L.C)
    if move is None:
        # no move: an interior leader without refine, refined enough, or a step past a limit
        if eJ or eC:
            J_new = L.J * rule.step_J ** eJ
            C_new = L.C * rule.step_C ** eC
            assert not (rule.J_min <= J_new <= rule.J_max and rule.C_min <= C_new <= rule.C_max)
        return
    a = move.added
    assert rule.J_min <= a.J <= rule.J_max and rule.C_min <= a.C <= rule.C_max
    if move.kind == "extend":
        assert eJ or eC
        assert a.J == pytest.approx(L.J * rule.step_J ** eJ, rel=1e-12)
        assert a.C == pytest.approx(L.C * rule.step_C ** eC, rel=1e-12)
        if eJ > 0:
            assert all(a.J > j for j in Js)  # beyond the upper edge leader: above every J
        if eJ < 0:
            assert all(a.J < j for j in Js)
        if eC > 0:
            assert all(a.C > c for c in Cs)
        if eC < 0:
            assert all(a.C < c for c in Cs)
    else:
        assert rule.refine and not eJ and not eC
        assert min(Js) < a.J < max(Js)
    # the retired slot is the farthest from the leader
    d = [log_distance(s, L, rule) for i, s in enumerate(slots) if i != lead]
    assert log_distance(move.retired, L, rule) == pytest.approx(max(d), rel=1e-12)


def refine_step(slots: list[Slot], lead: int, up: bool, rule: BankRule, k: int = 0
                ) -> tuple[list[Slot], int, moving.Move | None]:
    """One decision with ``lead`` above 0.97 and its upper (``up``) or lower J neighbour the
    second most probable: (the slots after it, that neighbour's index, the move)."""
    J = slots[lead].J
    side = [i for i, s in enumerate(slots) if (s.J > J if up else s.J < J)]
    nb = min(side, key=lambda i: abs(math.log(slots[i].J / J)))
    p = [0.001] * len(slots)
    p[nb] = 0.01
    p[lead] = 0.0
    p[lead] = 1.0 - sum(p)  # > 0.97: above every threshold drawn
    state, move = moving.decide(ready(slots, lead, rule), k, p, rule, DT)
    return list(state.slots), nb, move


@settings(max_examples=200, deadline=None)
@given(slots=banks(grid_C=False), rule=rules(), data=st.data())
def test_refine_takes_the_geometric_mean_toward_the_more_probable_neighbour(
        slots: list[Slot], rule: BankRule, data: st.DataObject) -> None:
    rule = BankRule(**{**rule.__dict__, "refine": True})
    Js = sorted(s.J for s in slots)
    interior = [i for i, s in enumerate(slots) if Js[0] < s.J < Js[-1]]
    if not interior:
        return
    lead = data.draw(st.sampled_from(interior))
    up = data.draw(st.booleans())
    _, nb, move = refine_step(slots, lead, up, rule)
    ratio = max(slots[nb].J, slots[lead].J) / min(slots[nb].J, slots[lead].J)
    if ratio <= rule.refine_min_step:
        assert move is None
        return
    assert move is not None and move.kind == "refine"
    assert move.added.J == pytest.approx(math.sqrt(slots[lead].J * slots[nb].J), rel=1e-12)
    assert move.added.C == slots[lead].C
    assert min(slots[lead].J, slots[nb].J) < move.added.J < max(slots[lead].J, slots[nb].J)


@pytest.mark.parametrize("up", [True, False])
@pytest.mark.parametrize("min_step", [1.05, 1.2, 1.5])
def test_refine_halves_the_spacing_until_the_min_step(up: bool, min_step: float) -> None:
    """Repeated on the same interior leader, each refinement halves the spacing in log J
    (ratio → √ratio) and the rule stops once the ratio is at most refine_min_step: spacing 2
    with min step 1.05 is refined 4 times (2, 1.41, 1.19, 1.09 → 1.044), with 1.2 twice,
    with 1.5 once."""
    rule = BankRule(moving=True, dwell=0.1, refine=True, refine_min_step=min_step,
                    J_min=1.0, J_max=1e9)
    slots = [Slot(f"h{i}", J0 * 2.0 ** i, C0) for i in range(-5, 6)]  # 11 slots, leader 5
    lead, ratios = 5, []
    for k in range(20):
        before = slots
        slots, nb, move = refine_step(before, lead, up, rule, k)
        ratio = max(before[nb].J, before[lead].J) / min(before[nb].J, before[lead].J)
        if move is None:
            assert ratio <= min_step
            break
        assert move.kind == "refine" and ratio > min_step
        ratios.append(ratio)
    else:
        pytest.fail("refinement never stopped")
    expected = {1.05: 4, 1.2: 2, 1.5: 1}[min_step]
    assert len(ratios) == expected
    np.testing.assert_allclose(ratios, [2.0 ** (0.5 ** i) for i in range(expected)],
                               rtol=1e-12)


def test_an_interior_leader_without_refine_does_not_move() -> None:
    rule = BankRule(moving=True, dwell=0.1, J_min=1.0, J_max=1e6)
    slots = [Slot(f"h{i}", J0 * (i + 1), C0) for i in range(4)]
    state, move = moving.decide(BankState(tuple(slots)), 0, [0.01, 0.97, 0.01, 0.01], rule, DT)
    assert move is None and state.slots == tuple(slots) and state.streak == 0


def test_a_corner_leader_of_a_grid_moves_on_both_axes() -> None:
    rule = BankRule(moving=True, dwell=0.1, step_J=2.0, step_C=1.5, J_min=1.0, J_max=1e6,
                    C_min=1.0, C_max=1e4)
    slots = [Slot(f"h{i}", j, c) for i, (j, c) in enumerate(
        [(J0, C0), (2 * J0, C0), (J0, 2 * C0), (2 * J0, 2 * C0)])]
    _, move = moving.decide(BankState(tuple(slots)), 3, [0.01, 0.01, 0.01, 0.97], rule, DT)
    assert move is not None and move.kind == "extend"
    assert (move.added.J, move.added.C) == (4 * J0, 3 * C0)
    assert move.index == 0 and move.retired == slots[0]  # the opposite corner


# ---------------------------------------------------------------- the streak over time


@settings(max_examples=150, deadline=None)
@given(slots=banks(grid_C=False), rule=rules(), data=st.data())
def test_never_moves_before_the_dwell(slots: list[Slot], rule: BankRule,
                                      data: st.DataObject) -> None:
    """Over a sequence of posteriors, a move happens only at a tick where the leader's streak
    (consecutive ticks leading above the threshold, counted here in plain Python, restarted
    after every decision) has reached dwell_ticks; and it happens at every such tick whose
    proposal is not None."""
    n, dwell = len(slots), rule.dwell_ticks(DT)
    ticks = data.draw(st.lists(st.tuples(st.integers(0, n - 1),
                                         st.sampled_from([0.3, 0.6, 0.85, 0.92, 0.99])),
                               min_size=1, max_size=60))
    state = BankState.initial(slots)
    leader, streak = -1, 0
    for k, (lead, mass) in enumerate(ticks):
        p = peaked(n, lead, mass)
        lead = int(np.argmax(p))
        held = p[lead] > rule.threshold
        streak = (streak + 1 if lead == leader else 1) if held else 0
        leader = lead
        before = state
        state, move = moving.decide(state, k, p, rule, DT)
        assert state.leader == leader
        if streak < dwell:
            assert move is None and state.streak == streak
            continue
        proposal = moving.propose(list(before.slots), lead, p, rule,
                                  f"m{before.added + 1}")
        assert (move is None) == (proposal is None)
        assert state.streak == 0
        streak = 0


def test_a_fixed_bank_never_moves() -> None:
    rule = BankRule(moving=False, dwell=0.1)
    slots = [Slot(f"h{i}", J0 * (i + 1), C0) for i in range(4)]
    state = BankState.initial(slots)
    for k in range(50):
        state, move = moving.decide(state, k, [0.001, 0.001, 0.001, 0.997], rule, DT)
        assert move is None
    assert state.slots == tuple(slots) and state.streak == 50


@settings(max_examples=100, deadline=None)
@given(runs=st.integers(1, 5), n=st.integers(2, 5), ticks=st.integers(1, 30),
       threshold=st.sampled_from([0.4, 0.7, 0.9]), seed=st.integers(0, 2**31))
def test_update_streak_batched_equals_the_per_run_loop(runs: int, n: int, ticks: int,
                                                       threshold: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    leader = np.full(runs, -1, dtype=np.int64)
    streak = np.zeros(runs, dtype=np.int64)
    per_run = [(-1, 0)] * runs
    for _ in range(ticks):
        w = rng.gamma(0.3, size=(runs, n)) + 1e-9
        p = w / w.sum(axis=1, keepdims=True)
        if rng.random() < 0.3:  # ties: the first of equals leads
            p[:, :2] = p[:, :1]
        leader, streak = moving.update_streak(p, leader, streak, threshold)
        for m in range(runs):
            lead_m, streak_m = per_run[m]
            now = int(np.argmax(p[m]))
            held = p[m, now] > threshold
            per_run[m] = (now, (streak_m + 1 if now == lead_m else 1) if held else 0)
        assert [(int(a), int(b)) for a, b in zip(leader, streak, strict=True)] == per_run
        assert leader.dtype == np.int64 and streak.dtype == np.int64


# ---------------------------------------------------------------- [bank] settings refused


@pytest.mark.parametrize(("bank", "parts"), [
    ({"threshold": 1.0}, ["'bank.threshold' = 1.0"]),
    ({"threshold": 0.0}, ["'bank.threshold' = 0.0"]),
    ({"moving": True, "threshold": 0.0005}, ["'bank.threshold' = 0.0005",
                                             "above posterior.floor"]),
    ({"moving": True, "threshold": 0.999}, ["'bank.threshold' = 0.999", "never"]),
    ({"dwell": 0.05}, ["'bank.dwell' = 0.05", "shorter than dt"]),
    ({"dwell": -1.0}, ["'bank.dwell' = -1.0"]),
    ({"step_J": 1.0}, ["'bank.step_J' = 1.0"]),
    ({"step_C": 0.5}, ["'bank.step_C' = 0.5"]),
    ({"J_min": 3000.0}, ["'bank.J_min' = 3000.0", "above a hypothesis J"]),
    ({"J_max": 5000.0}, ["'bank.J_max' = 5000.0", "below a hypothesis J"]),
    ({"C_max": 100.0}, ["'bank.C_max' = 100.0", "below a hypothesis C"]),
    ({"J_min": 0.0}, ["'bank.J_min' = 0.0"]),
    ({"refine_min_step": 1.0}, ["'bank.refine_min_step' = 1.0"]),
    ({"moving": "yes"}, ["'bank.moving' = 'yes'"]),
    ({"refine": 1}, ["'bank.refine' = 1"]),
], ids=lambda v: str(v) if isinstance(v, dict) else "")
def test_bad_bank_settings_are_refused_naming_field_and_value(
        write_scenario, bank: dict[str, object], parts: list[str]) -> None:
    path = write_scenario({"hypotheses": {"J_factors": [1.0, 2.0, 3.0, 4.0], "ids": DELETE},
                           "bank": bank})
    with pytest.raises(scenario.ScenarioError) as err:
        scenario.load(path)
    message = str(err.value)
    for part in parts:
        assert part in message, message


def test_a_single_hypothesis_cannot_move(write_scenario) -> None:
    path = write_scenario({"hypotheses": {"J_factors": [1.0], "ids": DELETE},
                           "bank": {"moving": True}})
    with pytest.raises(scenario.ScenarioError, match=re.escape("'bank.moving' = True")):
        scenario.load(path)


def test_good_bank_settings_load(write_scenario) -> None:
    path = write_scenario({"hypotheses": {"J_factors": [1.0, 2.0], "ids": DELETE},
                           "bank": {"moving": True, "dwell": 1.0, "step_J": 2.0,
                                    "J_max": 40000.0, "refine": True}})
    rule = scenario.load(path).bank
    assert (rule.moving, rule.dwell, rule.step_J, rule.J_max, rule.refine) == (
        True, 1.0, 2.0, 40000.0, True)
    assert rule.J_min == J0 / 10 and rule.C_min == C0 / 10 and rule.C_max == 10 * C0
