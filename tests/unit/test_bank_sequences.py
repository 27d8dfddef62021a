"""The offline sequences a worker runs and fusion checks it with (``pac.core.bank``).

Each recursion stops where it converges (one tick changes its matrix by at most
``CONVERGED_RTOL``), so a bank's start-up costs the same for a run of any length; the values
must be the same whoever computes them, and the full recursions' (``bank.build``, the engine's)
up to the rounding a converged recursion wanders by.
"""

from __future__ import annotations

import numpy as np
import pytest

from pac.core import bank, lqg, scenario

SCENARIOS = ("sim1", "remus-depth", "remus-depth-pitch", "heading-nonlinear")  # p = 2: pitch


@pytest.mark.parametrize("name", SCENARIOS)
def test_a_workers_own_sequences_equal_its_row_of_the_banks_bit_for_bit(name: str) -> None:
    """What a worker computes for itself (``only=i``) is what a replica computes for the
    whole bank at once: every array equal, bit for bit (a replica checks P to 1e-9 and u
    exactly, docs/protocol.md §8.1)."""
    sc = scenario.load(name)
    whole = bank.hypothesis_sequences(sc)
    for i, seq in enumerate(whole):
        own = bank.hypothesis_sequences(sc, only=i)[0]
        for field in ("P", "S", "lq_gain", "lq_gain_steady"):
            assert np.array_equal(getattr(own, field), getattr(seq, field)), (name, i, field)
        assert own.steps == seq.steps == sc.steps


@pytest.mark.parametrize("name", SCENARIOS)
def test_sequences_are_the_full_recursions_until_they_converge(name: str) -> None:
    """Reference: the full recursions over the scenario's ticks (``bank.hypothesis_bank``,
    what the engine runs). The kept ticks are theirs bit for bit (the same operations); the
    held values differ from theirs by the rounding a converged recursion wanders by, below
    1e-13 relative to the largest entry."""
    sc = scenario.load(name)
    fb = bank.hypothesis_bank(sc)
    for i, seq in enumerate(bank.hypothesis_sequences(sc)):
        T = min(len(seq.P), sc.steps)  # a slow filter converges past the horizon
        assert np.array_equal(seq.P[:T], fb.P[i, :T]) and np.array_equal(seq.S[:T], fb.S[i, :T])
        assert np.array_equal(seq.lq_gain, fb.lq_gain[i, seq.lq_from:])
        for k in range(sc.steps):
            P, L = fb.P[i, k], fb.lq_gain[i, k]
            assert np.max(np.abs(seq.covariance(k) - P)) <= 1e-13 * np.max(np.abs(P)), k
            assert np.max(np.abs(seq.gain(k) - L)) <= 1e-13 * np.max(np.abs(L)), k
            S = fb.S[i, k]
            assert np.max(np.abs(seq.innovation_variance(k) - S)) <= 1e-13 * np.max(np.abs(S))


def test_the_sequences_do_not_grow_with_the_run() -> None:
    """A ten-times longer run keeps the same ticks: P_i(k|k) from tick 0 and L_i(k) back from
    its horizon, bit for bit; its earlier gains hold the converged one."""
    short = scenario.load("sim1")
    long = short.with_duration(10 * short.steps * short.dt)
    assert long.steps == 10 * short.steps
    for a, b in zip(bank.hypothesis_sequences(short), bank.hypothesis_sequences(long),
                    strict=True):
        assert np.array_equal(a.P, b.P) and np.array_equal(a.S, b.S)
        assert np.array_equal(a.lq_gain, b.lq_gain)
        assert b.lq_from == long.steps - len(b.lq_gain)
        assert np.array_equal(b.gain(0), b.lq_gain[0])
        assert np.array_equal(b.gain(long.steps - 1), a.gain(short.steps - 1))
        assert np.array_equal(b.gain(long.steps), b.lq_gain_steady)


def test_the_steady_gain_of_a_model_does_not_depend_on_its_batch() -> None:
    """Each model's DARE iteration stops on its own: a worker's steady gain (past the horizon)
    is its row of the bank's."""
    sc = scenario.load("sim1")
    fb = bank.hypothesis_bank(sc)
    Wx = bank.weight_matrix(sc.state_weight, 3)
    whole = lqg.steady_state_gain(fb.Phi[:, 0], fb.G[:, 0], Wx, sc.control_weight)
    for i in range(len(sc.hypotheses)):
        own = lqg.steady_state_gain(fb.Phi[i:i + 1, 0], fb.G[i:i + 1, 0], Wx,
                                    sc.control_weight)
        assert np.array_equal(own[0], whole[i]), i
