"""What a hypothesis's filter reports for tick k from x̂_i(k−1|k−1) (docs/architecture.md §4).

Given the filter's previous estimate (or the prior at k = 0), z(k), u(k−1), ψ_cmd(k) and the
hypothesis's offline quantities (``pac.core.bank``: its Kalman gain K_i(k) and innovation
variance S_i(k) depend on no measurement, paper §V), the report of tick k is determined:

    x̂⁻ = Φ_i x̂(k−1|k−1) + G_i u(k−1)   (k = 0: x̂⁻ = x̂₀)
    ν = z(k) − H x̂⁻,   x̂_i(k|k) = x̂⁻ + K_i(k) ν,   ℓ_i(k) = −½ (ln 2πS_i(k) + ν²/S_i(k))  (eq. 7)
    u_i(k) = −L_i(k) (x̂_i(k|k) − [ψ_cmd(k), 0, 0])

— the worker's ``kalman.step`` and ``lqg.control`` with the gain of the offline covariance,
on plain floats: a 3-state step is a few dozen multiplications, cheaper in Python than the
per-call overhead of numpy on 3 × 3 arrays (bench/bench_report_check.py). Fusion checks each
report against it (``pac.fusion.plausibility``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pac.core import Array, kalman, model

Vec3 = tuple[float, ...]
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class Model:
    """One hypothesis's model and offline gains as plain floats (``kalman_gain[k]`` = K_i(k),
    ``S[k]`` = S_i(k), ``lq_gain[k]`` = L_i(k); past the last tick the last value holds)."""

    Phi: tuple[Vec3, Vec3, Vec3]
    G: Vec3
    kalman_gain: list[Vec3]
    S: list[float]
    lq_gain: list[Vec3]
    lq_gain_steady: Vec3


def offline_model(Phi: Array, G: Array, Qd: Array, R: float, P0: Array, P: Array,
                  S: Array, lq_gain: Array, lq_gain_steady: Array) -> Model:
    """:class:`Model` from the offline sequences P_i(k|k) (T, 3, 3) and S_i(k) (T,): the
    Kalman gain of tick k is the worker's, K = P⁻Hᵀ/S with P⁻ = Φ P(k−1|k−1) Φᵀ + Q_d
    (P⁻ = P₀ at k = 0), computed with ``pac.core.kalman`` for every tick at once."""
    P_pred = np.concatenate([np.asarray(P0)[None], kalman.predict_covariance(P[:-1], Phi, Qd)])
    K = kalman.kalman_gain(P_pred, model.MEASUREMENT_MATRIX, S)

    def vec(a: Array) -> Vec3:
        return (float(a[0]), float(a[1]), float(a[2]))

    return Model(Phi=(vec(Phi[0]), vec(Phi[1]), vec(Phi[2])), G=vec(G),
                 kalman_gain=[vec(k) for k in K], S=[float(s) for s in S],
                 lq_gain=[vec(L) for L in lq_gain], lq_gain_steady=vec(lq_gain_steady))


def expected_report(m: Model, k: int, x_prev: Sequence[float], z: float, u_prev: float,
                    psi_cmd: float) -> tuple[Vec3, float, float]:
    """(x̂_i(k|k), ℓ_i(k), u_i(k)) of the filter that held ``x_prev`` = x̂_i(k−1|k−1) (at
    k = 0 the prior x̂₀), given z(k), u(k−1) and ψ_cmd(k)."""
    if k == 0:
        p0, p1, p2 = x_prev[0], x_prev[1], x_prev[2]
    else:
        (a, b, c), (d, e, f), (g, h, i) = m.Phi
        x0, x1, x2 = x_prev[0], x_prev[1], x_prev[2]
        p0 = a * x0 + b * x1 + c * x2 + m.G[0] * u_prev
        p1 = d * x0 + e * x1 + f * x2 + m.G[1] * u_prev
        p2 = g * x0 + h * x1 + i * x2 + m.G[2] * u_prev
    j = min(k, len(m.S) - 1)
    K, S = m.kalman_gain[j], m.S[j]
    nu = z - p0  # H = [1, 0, 0]
    x = (p0 + K[0] * nu, p1 + K[1] * nu, p2 + K[2] * nu)
    loglik = -0.5 * (_LOG_2PI + math.log(S) + nu * nu / S)
    L = m.lq_gain[k] if k < len(m.lq_gain) else m.lq_gain_steady
    u = -((x[0] - psi_cmd) * L[0] + x[1] * L[1] + x[2] * L[2])
    return x, loglik, u
