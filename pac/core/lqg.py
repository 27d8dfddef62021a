"""LQ gains of the separation control (paper eq. 4), batched over hypotheses.

Cost Σ_{k=0}^{S-1} (eᵀ W_x e + w_u u²) + e(S)ᵀ W_f e(S), with e = x − x_ref. Backward Riccati:

    S_S = W_f,   L(k) = (w_u + Gᵀ S_{k+1} G)⁻¹ Gᵀ S_{k+1} Φ,
    S_k = W_x + Φᵀ S_{k+1} (Φ − G L(k))

The paper's weights are W_f = 50·I, W_x = I, w_u = 1. The gains depend on no measurement and
are computed offline once per hypothesis (paper §V).
"""

from __future__ import annotations

import numpy as np

from pac.core import Array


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
        L[..., k, :], Sk = riccati_step(Sk, Phi[..., k, :, :], G[..., k, :], state_weight,
                                        control_weight)
    return L


def riccati_step(S_next: Array, Phi: Array, G: Array, state_weight: Array,
                 control_weight: float) -> tuple[Array, Array]:
    """One step of the backward recursion above: ``(L(k), S_k)`` from S_{k+1} = ``S_next``
    and the model ``Phi (..., n, n)``, ``G (..., n)`` over [k, k+1) (S_k symmetrized)."""
    SG = S_next @ G[..., :, None]  # (..., n, 1)
    denom = control_weight + (G[..., None, :] @ SG)[..., 0, 0]
    L_k = (np.swapaxes(SG, -1, -2) @ Phi)[..., 0, :] / denom[..., None]
    closed = Phi - G[..., :, None] * L_k[..., None, :]
    Sk = state_weight + np.swapaxes(Phi, -1, -2) @ S_next @ closed
    return L_k, 0.5 * (Sk + np.swapaxes(Sk, -1, -2))


def control(x_hat: Array, L: Array, x_ref: Array) -> Array:
    """Separation control u = −L (x̂ − x_ref) (paper §V: deterministic gain × causal estimate).

    ``x_hat (..., m, n)`` or ``(n,)`` row vectors sharing ``L (..., n)``."""
    out: Array = -((x_hat - x_ref) @ L[..., :, None])[..., 0]
    return out


#: The Riccati iteration has converged when one step changes X by at most this, relative.
DARE_RTOL = 1e-14
DARE_MAX_STEPS = 100_000


def steady_state_gain(
    Phi: Array, G: Array, state_weight: Array, control_weight: float
) -> Array:
    """Infinite-horizon gain, batched over leading axes of ``Phi (..., n, n)``, ``G (...,
    n)``: the backward Riccati recursion above iterated from X = W_x until it is stationary,
    i.e. the stabilizing solution X of the discrete algebraic Riccati equation (the tests
    check it against scipy.linalg.solve_discrete_are), then L = (w_u + GᵀXG)⁻¹ GᵀXΦ. For
    open-ended deployments. Each model's iteration stops on its own, so its gain is the same
    whichever others share the batch (a worker computes its own, fusion the whole bank's)."""
    Phi = np.asarray(Phi, dtype=float)
    G = np.asarray(G, dtype=float)[..., :, None]  # (..., n, 1)
    Gt, Phit = np.swapaxes(G, -1, -2), np.swapaxes(Phi, -1, -2)
    X = np.broadcast_to(state_weight, Phi.shape).copy()
    done = np.zeros(Phi.shape[:-2], dtype=bool)
    for _ in range(DARE_MAX_STEPS):
        L = (Gt @ X @ Phi) / (control_weight + Gt @ X @ G)
        X_next = state_weight + Phit @ X @ (Phi - G @ L)
        X_next = 0.5 * (X_next + np.swapaxes(X_next, -1, -2))
        stationary = (np.max(np.abs(X_next - X), axis=(-2, -1))
                      <= DARE_RTOL * np.max(np.abs(X_next), axis=(-2, -1)))
        X = np.where(done[..., None, None], X, X_next)
        done = done | stationary
        if np.all(done):
            break
    out: Array = ((Gt @ X @ Phi) / (control_weight + Gt @ X @ G))[..., 0, :]
    return out
