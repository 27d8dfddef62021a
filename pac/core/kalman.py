"""Kalman filter steps and the innovation log-likelihood of paper eqs. (7)–(9).

Pure functions on arrays. States are row vectors: ``x (..., n)``, and a model ``Phi (..., n, n)``
applies to a whole stack ``x (..., m, n)`` of states that share it, so the in-process engine lays
its batch out filter-major — ``x (F, runs, n)`` with ``Phi (F, n, n)`` — and every tick is one
small matrix product per filter. Covariances, innovation
variances and gains depend on no measurement (paper §V), so :func:`covariance_sequence`
precomputes them once per hypothesis; the mean recursions then run vectorized over Monte Carlo runs.

The measurement is a p-vector y = H x + v, ``H (p, n)``, ``R (p, p)``: the innovation is
``ν (..., p)``, its covariance ``S (..., p, p)`` and the gain ``K (..., n, p)``. With p = 1 every
function does the scalar filter's floating-point operations (S a number, K = P⁻Hᵀ / S), so the
paper's one-output models give the same bits as a scalar filter.
"""

from __future__ import annotations

import numpy as np

from pac.core import Array

_LOG_2PI = float(np.log(2.0 * np.pi))


def _scalar(H: Array) -> bool:
    """Whether the measurement is one output (p = 1): the scalar filter's operations."""
    return H.shape[0] == 1


def predict_mean(x: Array, Phi: Array, G: Array, u: Array | float) -> Array:
    """x̂⁻ = Φ x̂ + G u, computed on row vectors as x Φᵀ + u Gᵀ.

    ``x (..., m, n)`` or ``(n,)``; ``Phi (..., n, n)``; ``G`` broadcastable against ``x``
    (``(n,)``, or ``(F, 1, n)`` for a filter-major stack); ``u`` broadcastable to ``x[..., 0]``.
    """
    return x @ np.swapaxes(Phi, -1, -2) + np.asarray(u)[..., None] * G


def predict_covariance(P: Array, Phi: Array, Qd: Array) -> Array:
    """P⁻ = Φ P Φᵀ + Q_d."""
    return Phi @ P @ np.swapaxes(Phi, -1, -2) + Qd


def innovation(z: Array, x_pred: Array, H: Array) -> Array:
    """ν = z − H x̂⁻ (eq. 8): ``z (..., p)``, ``x_pred (..., n)`` → ``(..., p)``."""
    z = np.asarray(z)
    if _scalar(H):
        return (z[..., 0] - x_pred @ H[0])[..., None]
    return z - x_pred @ H.T


def innovation_variance(P_pred: Array, H: Array, R: Array) -> Array:
    """S = H P⁻ Hᵀ + R (eq. 9): ``(..., p, p)``."""
    if _scalar(H):
        h = H[0]
        return (np.einsum("i,...ij,j->...", h, P_pred, h) + R[0, 0])[..., None, None]
    return H @ P_pred @ H.T + R


def kalman_gain(P_pred: Array, H: Array, S: Array) -> Array:
    """K = P⁻ Hᵀ S⁻¹: ``(..., n, p)``."""
    if _scalar(H):
        return ((P_pred @ H[0]) / S[..., 0, 0][..., None])[..., None]
    # S and P⁻ are symmetric: Kᵀ = S⁻¹ H P⁻
    return np.swapaxes(np.linalg.solve(S, H @ P_pred), -1, -2)


def update_mean(x_pred: Array, gain: Array, nu: Array) -> Array:
    """x̂ = x̂⁻ + K ν: ``gain (..., n, p)``, ``nu (..., p)``."""
    if gain.shape[-1] == 1:
        return x_pred + gain[..., 0] * nu[..., 0][..., None]
    return x_pred + (gain @ nu[..., None])[..., 0]


def update_covariance(P_pred: Array, gain: Array, H: Array, R: Array) -> Array:
    """Joseph form P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ (symmetric, positive semi-definite)."""
    n = P_pred.shape[-1]
    if _scalar(H):
        g = gain[..., 0]
        IKH = np.eye(n) - g[..., :, None] * H[0][None, :]
        return (IKH @ P_pred @ np.swapaxes(IKH, -1, -2)
                + R[0, 0] * g[..., :, None] * g[..., None, :])
    IKH = np.eye(n) - gain @ H
    return (IKH @ P_pred @ np.swapaxes(IKH, -1, -2)
            + gain @ R @ np.swapaxes(gain, -1, -2))


def loglik_offset(S: Array) -> Array:
    """−½ ln det(2π S) = −½ (p ln 2π + ln det S): the measurement-independent part of ℓ
    (eq. 7), ``S (..., p, p)`` → ``(...)``."""
    if S.shape[-1] == 1:
        out: Array = -0.5 * np.log(2.0 * np.pi * S[..., 0, 0])
        return out
    _, logdet = np.linalg.slogdet(S)
    p = S.shape[-1]
    out = -0.5 * (p * _LOG_2PI + logdet)
    return out


def half_precision(S: Array) -> Array:
    """½ S⁻¹ (``(..., p, p)``): the quadratic part of ℓ is −νᵀ (½ S⁻¹) ν (eq. 7); for p = 1
    the scalar 1 / (2 S) as ``0.5 / S``."""
    if S.shape[-1] == 1:
        out: Array = 0.5 / S
        return out
    inv: Array = 0.5 * np.linalg.inv(S)
    return inv


def innovation_loglik(nu: Array, S: Array) -> Array:
    """ℓ = −½ (p ln 2π + ln det S + νᵀ S⁻¹ ν): the log of eq. (7) including its normalization
    (the paper's scalar −½ (ln 2πS + ν²/S) at p = 1); ``nu (..., p)``, ``S (..., p, p)``."""
    if nu.shape[-1] == 1:
        s, v = S[..., 0, 0], nu[..., 0]
        out: Array = -0.5 * (_LOG_2PI + np.log(s) + v * v / s)
        return out
    p = nu.shape[-1]
    _, logdet = np.linalg.slogdet(S)
    quad = np.einsum("...a,...a->...", nu, np.linalg.solve(S, nu[..., None])[..., 0])
    out = -0.5 * (p * _LOG_2PI + logdet + quad)
    return out


def step(
    x: Array,
    P: Array,
    z: Array,
    u_prev: Array | float,
    Phi: Array,
    G: Array,
    Qd: Array,
    H: Array,
    R: Array,
    *,
    first: bool = False,
) -> tuple[Array, Array, Array]:
    """One tick of the timing convention of docs/architecture.md §4: predict with u(k−1) (skipped
    at k = 0), update with z(k) ``(..., p)``.  Returns ``(x̂(k|k), P(k|k), ℓ(k))``."""
    if first:
        x_pred, P_pred = x, P
    else:
        x_pred = predict_mean(x, Phi, G, u_prev)
        P_pred = predict_covariance(P, Phi, Qd)
    gain, S, P_new = covariance_update(P_pred, H, R)
    nu = innovation(z, x_pred, H)
    if x_pred.ndim == P_pred.ndim:  # a stack x (..., m, n) of states sharing each P (..., n, n)
        S, gain = S[..., None, :, :], gain[..., None, :, :]
    return update_mean(x_pred, gain, nu), P_new, innovation_loglik(nu, S)


def covariance_sequence(
    Phi: Array, Qd: Array, H: Array, R: Array, P0: Array
) -> tuple[Array, Array, Array]:
    """Measurement-independent filter quantities for every tick (paper §V).

    ``Phi (..., steps, n, n)`` is the model in force over [k, k+1) (broadcast a time-invariant
    model with ``np.broadcast_to``); ``Phi[..., k-1]`` predicts into tick k.

    Returns
    -------
    gain : (..., steps, n, p)    Kalman gain at tick k
    S : (..., steps, p, p)       innovation covariance at tick k (eq. 9)
    P : (..., steps, n, n)       posterior covariance P(k|k)
    """
    *lead, steps, n, _ = Phi.shape
    p = H.shape[0]
    gains = np.empty((*lead, steps, n, p))
    S_seq = np.empty((*lead, steps, p, p))
    P_seq = np.empty((*lead, steps, n, n))
    P = np.broadcast_to(P0, (*lead, n, n)).copy()
    for k in range(steps):
        P_pred = predict_covariance(P, Phi[..., k - 1, :, :], Qd) if k > 0 else P
        gain, S, P = covariance_update(P_pred, H, R)
        gains[..., k, :, :], S_seq[..., k, :, :], P_seq[..., k, :, :] = gain, S, P
    return gains, S_seq, P_seq


def covariance_update(P_pred: Array, H: Array, R: Array) -> tuple[Array, Array, Array]:
    """The measurement update of the covariance alone (eq. 9 and the Joseph form): returns
    ``(K, S, P(k|k))`` for ``P_pred = P(k|k−1)``."""
    S = innovation_variance(P_pred, H, R)
    gain = kalman_gain(P_pred, H, S)
    return gain, S, update_covariance(P_pred, gain, H, R)
