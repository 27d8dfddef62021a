"""Kalman filter steps and the innovation log-likelihood of paper eqs. (7)–(9).

Pure functions on arrays. States are row vectors: ``x (..., n)``, and a model ``Phi (..., n, n)``
applies to a whole stack ``x (..., m, n)`` of states that share it, so the in-process engine lays
its batch out filter-major — ``x (F, runs, n)`` with ``Phi (F, n, n)`` — and every tick is one
small matrix product per filter. Covariances, innovation
variances and gains depend on no measurement (paper §V), so :func:`covariance_sequence`
precomputes them once per hypothesis; the mean recursions then run vectorized over Monte Carlo runs.
"""

from __future__ import annotations

import numpy as np

from pac.core import Array

_LOG_2PI = float(np.log(2.0 * np.pi))


def predict_mean(x: Array, Phi: Array, G: Array, u: Array | float) -> Array:
    """x̂⁻ = Φ x̂ + G u, computed on row vectors as x Φᵀ + u Gᵀ.

    ``x (..., m, n)`` or ``(n,)``; ``Phi (..., n, n)``; ``G`` broadcastable against ``x``
    (``(n,)``, or ``(F, 1, n)`` for a filter-major stack); ``u`` broadcastable to ``x[..., 0]``.
    """
    return x @ np.swapaxes(Phi, -1, -2) + np.asarray(u)[..., None] * G


def predict_covariance(P: Array, Phi: Array, Qd: Array) -> Array:
    """P⁻ = Φ P Φᵀ + Q_d."""
    return Phi @ P @ np.swapaxes(Phi, -1, -2) + Qd


def innovation(z: Array | float, x_pred: Array, Hm: Array) -> Array:
    """ν = z − H x̂⁻ (eq. 8) for a scalar measurement, ``Hm (n,)``."""
    return np.asarray(z) - x_pred @ Hm


def innovation_variance(P_pred: Array, Hm: Array, R: float) -> Array:
    """S = H P⁻ Hᵀ + R (eq. 9)."""
    return np.einsum("i,...ij,j->...", Hm, P_pred, Hm) + R


def kalman_gain(P_pred: Array, Hm: Array, S: Array) -> Array:
    """K = P⁻ Hᵀ / S."""
    return (P_pred @ Hm) / np.asarray(S)[..., None]


def update_mean(x_pred: Array, gain: Array, nu: Array) -> Array:
    """x̂ = x̂⁻ + K ν."""
    return x_pred + gain * np.asarray(nu)[..., None]


def update_covariance(P_pred: Array, gain: Array, Hm: Array, R: float) -> Array:
    """Joseph form P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ (symmetric, positive semi-definite)."""
    n = P_pred.shape[-1]
    IKH = np.eye(n) - gain[..., :, None] * Hm[None, :]
    return IKH @ P_pred @ np.swapaxes(IKH, -1, -2) + R * gain[..., :, None] * gain[..., None, :]


def innovation_loglik(nu: Array, S: Array) -> Array:
    """ℓ = −½ (ln(2π S) + ν²/S): the log of eq. (7) including its normalization."""
    return -0.5 * (_LOG_2PI + np.log(S) + nu * nu / S)


def step(
    x: Array,
    P: Array,
    z: Array | float,
    u_prev: Array | float,
    Phi: Array,
    G: Array,
    Qd: Array,
    Hm: Array,
    R: float,
    *,
    first: bool = False,
) -> tuple[Array, Array, Array]:
    """One tick of the timing convention of docs/architecture.md §4: predict with u(k−1) (skipped
    at k = 0),
    update with z(k).  Returns ``(x̂(k|k), P(k|k), ℓ(k))``."""
    if first:
        x_pred, P_pred = x, P
    else:
        x_pred = predict_mean(x, Phi, G, u_prev)
        P_pred = predict_covariance(P, Phi, Qd)
    gain, S, P_new = covariance_update(P_pred, Hm, R)
    nu = innovation(z, x_pred, Hm)
    if x_pred.ndim == P_pred.ndim:  # a stack x (..., m, n) of states sharing each P (..., n, n)
        S, gain_x = S[..., None], gain[..., None, :]
    else:
        gain_x = gain
    return update_mean(x_pred, gain_x, nu), P_new, innovation_loglik(nu, S)


def covariance_sequence(
    Phi: Array, Qd: Array, Hm: Array, R: float, P0: Array
) -> tuple[Array, Array, Array]:
    """Measurement-independent filter quantities for every tick (paper §V).

    ``Phi (..., steps, n, n)`` is the model in force over [k, k+1) (broadcast a time-invariant
    model with ``np.broadcast_to``); ``Phi[..., k-1]`` predicts into tick k.

    Returns
    -------
    gain : (..., steps, n)       Kalman gain at tick k
    S : (..., steps)             innovation variance at tick k (eq. 9)
    P : (..., steps, n, n)       posterior covariance P(k|k)
    """
    *lead, steps, n, _ = Phi.shape
    gains = np.empty((*lead, steps, n))
    S_seq = np.empty((*lead, steps))
    P_seq = np.empty((*lead, steps, n, n))
    P = np.broadcast_to(P0, (*lead, n, n)).copy()
    for k in range(steps):
        P_pred = predict_covariance(P, Phi[..., k - 1, :, :], Qd) if k > 0 else P
        gain, S, P = covariance_update(P_pred, Hm, R)
        gains[..., k, :], S_seq[..., k], P_seq[..., k, :, :] = gain, S, P
    return gains, S_seq, P_seq


def covariance_update(P_pred: Array, Hm: Array, R: float) -> tuple[Array, Array, Array]:
    """The measurement update of the covariance alone (eq. 9 and the Joseph form): returns
    ``(K, S, P(k|k))`` for ``P_pred = P(k|k−1)``."""
    S = innovation_variance(P_pred, Hm, R)
    gain = kalman_gain(P_pred, Hm, S)
    return gain, S, update_covariance(P_pred, gain, Hm, R)
