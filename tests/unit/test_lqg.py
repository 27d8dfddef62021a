"""LQ gains of the separation control, paper eq. (4) with the §IV weights.

References: scipy.linalg.solve_discrete_are (computed in the test) for the steady-state gain,
and the textbook backward Riccati recursion written below (Lewis, Vrabie & Syrmos, *Optimal
Control*, Table 2.2-1: S_k = Q + ΦᵀS_{k+1}Φ − ΦᵀS_{k+1}G (R + GᵀS_{k+1}G)⁻¹ GᵀS_{k+1}Φ).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from pac.core import lqg, model

J0, T, C0, GAIN, DT = 2560.0, 0.3, 150.0, 7680.0, 0.1
W_X, W_U, W_F = np.eye(3), 1.0, 50.0 * np.eye(3)  # paper §IV: A = I, B = 1, C = 50·I


def paper_model(J: float) -> tuple[np.ndarray, np.ndarray]:
    return model.discrete_model(J, C0, T, GAIN, DT)


def textbook_backward_riccati(Phis, Gs, Q, r, Sf):
    """Plain loop, textbook (non-Joseph) form, one tick at a time."""
    steps = len(Phis)
    L = np.empty((steps, 3))
    S = Sf.copy()
    for k in range(steps - 1, -1, -1):
        A, B = Phis[k], Gs[k][:, None]
        M = r + (B.T @ S @ B)[0, 0]
        L[k] = (B.T @ S @ A)[0] / M
        S = Q + A.T @ S @ A - (A.T @ S @ B) @ (B.T @ S @ A) / M
    return L


def dare_gain(Phi, G, Q, r):
    """L = (r + GᵀXG)⁻¹ GᵀXΦ with X from scipy.linalg.solve_discrete_are."""
    B = G[:, None]
    X = solve_discrete_are(Phi, B, Q, np.array([[r]]))
    return ((B.T @ X @ Phi) / (r + B.T @ X @ B))[0]


@pytest.mark.parametrize("factor", [1.0, 2.0, 3.0, 4.0])
def test_finite_horizon_equals_textbook_recursion_paper_weights(factor):
    """Paper weights (terminal 50·I, state I, control 1) over 600 ticks (sim1's horizon): every
    L(k) equals the textbook recursion to 1e-12."""
    Phi, G = paper_model(factor * J0)
    steps = 600
    Phis, Gs = np.broadcast_to(Phi, (steps, 3, 3)), np.broadcast_to(G, (steps, 3))
    L = lqg.finite_horizon_gains(Phis, Gs, W_X, W_U, W_F)
    L_ref = textbook_backward_riccati(Phis, Gs, W_X, W_U, W_F)
    assert L.shape == (steps, 3)
    np.testing.assert_allclose(L, L_ref, rtol=1e-12, atol=1e-12)
    # The last gain is the one-step problem with S_S = 50·I, by hand.
    last = 50.0 * (G @ Phi) / (1.0 + 50.0 * G @ G)
    np.testing.assert_allclose(L[-1], last, rtol=1e-13)


@pytest.mark.parametrize("factor", [1.0, 2.0, 3.0, 4.0])
def test_long_horizon_converges_to_dare_gain(factor):
    """At k = 0 of a long horizon the finite gain is the infinite-horizon gain; both equal the
    gain from scipy.linalg.solve_discrete_are computed here."""
    Phi, G = paper_model(factor * J0)
    steps = 3000
    L = lqg.finite_horizon_gains(
        np.broadcast_to(Phi, (steps, 3, 3)), np.broadcast_to(G, (steps, 3)), W_X, W_U, W_F
    )
    L_dare = dare_gain(Phi, G, W_X, W_U)
    L_ss = lqg.steady_state_gain(Phi, G, W_X, W_U)
    np.testing.assert_allclose(L_ss, L_dare, rtol=1e-10)
    np.testing.assert_allclose(L[0], L_dare, rtol=1e-8)
    # The terminal weight matters only near the end: far from it the gain has settled.
    np.testing.assert_allclose(L[steps // 2], L_dare, rtol=1e-8)
    # LQR closed loop is stable.
    assert np.max(np.abs(np.linalg.eigvals(Phi - np.outer(G, L_ss)))) < 1.0


def test_steady_state_gain_batched():
    Phis, Gs = zip(*(paper_model(f * J0) for f in (1.0, 2.0, 3.0, 4.0)), strict=True)
    Phi, G = np.stack(Phis), np.stack(Gs)
    L = lqg.steady_state_gain(Phi, G, W_X, W_U)
    assert L.shape == (4, 3)
    for i in range(4):
        np.testing.assert_allclose(L[i], dare_gain(Phi[i], G[i], W_X, W_U), rtol=1e-10)


def test_time_varying_model():
    """The desired controller knows J(t): a model that switches from J0 to 4·J0 halfway (sim2's
    change) equals the textbook recursion with the per-tick model."""
    steps, k_change = 400, 150
    Phi1, G1 = paper_model(J0)
    Phi4, G4 = paper_model(4 * J0)
    Phis = np.stack([Phi1 if k < k_change else Phi4 for k in range(steps)])
    Gs = np.stack([G1 if k < k_change else G4 for k in range(steps)])
    L = lqg.finite_horizon_gains(Phis, Gs, W_X, W_U, W_F)
    np.testing.assert_allclose(L, textbook_backward_riccati(Phis, Gs, W_X, W_U, W_F),
                               rtol=1e-12, atol=1e-12)
    # The gains before the change are not the J0 gains: the future model enters the Riccati.
    L_const = lqg.finite_horizon_gains(np.broadcast_to(Phi1, (steps, 3, 3)),
                                       np.broadcast_to(G1, (steps, 3)), W_X, W_U, W_F)
    assert np.max(np.abs(L[k_change - 1] - L_const[k_change - 1])) > 1e-3


def test_finite_horizon_batched_over_hypotheses():
    """(H, S, n, n) equals each hypothesis alone, with non-paper weights too."""
    steps = 120
    Phis, Gs = zip(*(paper_model(f * J0) for f in (1.0, 2.0, 3.0)), strict=True)
    Phi = np.stack([np.broadcast_to(p, (steps, 3, 3)) for p in Phis])
    G = np.stack([np.broadcast_to(g, (steps, 3)) for g in Gs])
    Wx, wu, Wf = np.diag([2.0, 0.5, 0.1]), 0.3, np.diag([10.0, 5.0, 1.0])
    L = lqg.finite_horizon_gains(Phi, G, Wx, wu, Wf)
    assert L.shape == (3, steps, 3)
    for h in range(3):
        np.testing.assert_allclose(L[h], textbook_backward_riccati(Phi[h], G[h], Wx, wu, Wf),
                                   rtol=1e-12, atol=1e-12)


def test_control_sign_and_shape():
    """u = −L (x̂ − x_ref): a heading above the command with L₁ > 0 gives a negative control."""
    Phi, G = paper_model(J0)
    L = lqg.steady_state_gain(Phi, G, W_X, W_U)
    assert L[0] > 0
    x_ref = np.array([10.0, 0.0, 0.0])
    u = lqg.control(np.array([12.0, 0.0, 0.0]), L, x_ref)
    assert np.shape(u) == ()
    assert u == pytest.approx(-2.0 * L[0], rel=1e-14)
    assert lqg.control(x_ref, L, x_ref) == 0.0
    # Filter-major stack: x̂ (F, m, n) with L (F, n) gives (F, m).
    rng = np.random.default_rng(0)
    Ls = rng.standard_normal((4, 3))
    xs = rng.standard_normal((4, 5, 3))
    us = lqg.control(xs, Ls, x_ref)
    assert us.shape == (4, 5)
    for f in range(4):
        for m in range(5):
            assert us[f, m] == pytest.approx(-(Ls[f] @ (xs[f, m] - x_ref)), rel=1e-13, abs=1e-14)
