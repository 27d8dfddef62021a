"""LQ gains of the separation control (paper eq. 4), batched over hypotheses.

Cost Σ_{k=0}^{S-1} (eᵀ W_x e + w_u u²) + e(S)ᵀ W_f e(S), with e = x − x_ref. Backward Riccati:

    S_S = W_f,   L(k) = (w_u + Gᵀ S_{k+1} G)⁻¹ Gᵀ S_{k+1} Φ,
    S_k = W_x + Φᵀ S_{k+1} (Φ − G L(k))

The paper's weights are W_f = 50·I, W_x = I, w_u = 1. The gains depend on no measurement and
are computed offline once per hypothesis (paper §V).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_discrete_are

Array = NDArray[np.float64]


def finite_horizon_gains(
    Phi: Array, G: Array, state_weight: Array, control_weight: float, terminal_weight: Array
) -> Array:
    """Gains L(k), k = 0..S−1, of the finite-horizon LQ problem.

    ``Phi (..., S, n, n)`` and ``G (..., S, n)`` are the model over [k, k+1) (time-varying
    models are allowed: the desired controller knows J(t)). Returns ``L (..., S, n)`` with
    u(k) = −L(k)·e(k).
    """
    *lead, steps, n, _ = Phi.shape
    L = np.empty((*lead, steps, n))
    Sk = np.broadcast_to(terminal_weight, (*lead, n, n)).copy()
    for k in range(steps - 1, -1, -1):
        Phi_k, G_k = Phi[..., k, :, :], G[..., k, :]
        SG = Sk @ G_k[..., :, None]  # (..., n, 1)
        denom = control_weight + (G_k[..., None, :] @ SG)[..., 0, 0]
        L_k = (np.swapaxes(SG, -1, -2) @ Phi_k)[..., 0, :] / denom[..., None]
        closed = Phi_k - G_k[..., :, None] * L_k[..., None, :]
        Sk = state_weight + np.swapaxes(Phi_k, -1, -2) @ Sk @ closed
        Sk = 0.5 * (Sk + np.swapaxes(Sk, -1, -2))
        L[..., k, :] = L_k
    return L


def control(x_hat: Array, L: Array, x_ref: Array) -> Array:
    """Separation control u = −L (x̂ − x_ref) (paper §V: deterministic gain × causal estimate).

    ``x_hat (..., m, n)`` or ``(n,)`` row vectors sharing ``L (..., n)``."""
    out: Array = -((x_hat - x_ref) @ L[..., :, None])[..., 0]
    return out


def steady_state_gain(
    Phi: Array, G: Array, state_weight: Array, control_weight: float
) -> Array:
    """Infinite-horizon gain from the discrete algebraic Riccati equation, batched over leading
    axes of ``Phi (..., n, n)``, ``G (..., n)``. For open-ended deployments."""
    Phi = np.asarray(Phi, dtype=float)
    G = np.asarray(G, dtype=float)
    lead = Phi.shape[:-2]
    n = Phi.shape[-1]
    out = np.empty((*lead, n))
    for idx in np.ndindex(*lead):
        A, B = Phi[idx], G[idx][:, None]
        X = solve_discrete_are(A, B, state_weight, np.array([[control_weight]]))
        out[idx] = np.linalg.solve(control_weight + B.T @ X @ B, B.T @ X @ A)[0]
    return out
