"""What a hypothesis's filter reports for tick k from x̂_i(k−1|k−1) (docs/architecture.md §4).

Given the filter's previous estimate (or the prior at k = 0), z(k), u(k−1), ψ_cmd(k) and the
hypothesis's offline quantities (``pac.core.bank``: its Kalman gain K_i(k) and innovation
variance S_i(k) depend on no measurement, paper §V), the report of tick k is determined:

    x̂⁻ = Φ_i x̂(k−1|k−1) + G_i u(k−1)   (k = 0: x̂⁻ = x̂₀)
    ν = z(k) − H x̂⁻,   x̂_i(k|k) = x̂⁻ + K_i(k) ν,
    ℓ_i(k) = −½ (p ln 2π + ln det S_i(k) + νᵀ S_i(k)⁻¹ ν)   (eq. 7; −½ (ln 2πS + ν²/S) at p = 1)
    u_i(k) = −L_i(k) (x̂_i(k|k) − x_ref(k)),   x_ref(k) = ψ_cmd(k) on the reference state, 0
    elsewhere

— the worker's ``kalman.step`` and ``lqg.control`` with the gain of the offline covariance,
on plain floats, for a model of any state size n and p outputs (docs/models.md): a step of a
few states is a few dozen multiplications, cheaper in Python than the per-call overhead of
numpy on small arrays (bench/bench_report_check.py). The paper's model (n = 3, the heading
measured and commanded) has a path of its own, written out. Fusion checks each report against
it (``pac.fusion.plausibility``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pac.core import Array, bank, kalman, model
from pac.core.scenario import Scenario

Vec = tuple[float, ...]
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class Model:
    """One hypothesis's model and offline gains as plain floats (``kalman_gain[k]`` = K_i(k)
    (n × p, row-major: K[i p + j]), ``S[k]`` = S_i(k) (p × p, row-major), past the last tick
    the last value holds; ``lq_gain[k − lq_from]`` = L_i(k) up to the horizon, the first row
    before ``lq_from``, the steady gain after it: :class:`pac.core.bank.HypothesisSequences`),
    its measurement matrix ``H`` (p rows) and the index ``reference`` of the state the
    command sets. With p > 1, ``precision[k]`` is S_i(k)⁻¹ (row-major) and ``log_det[k]`` ln
    det S_i(k) (for ℓ, eq. 7)."""

    Phi: tuple[Vec, ...]
    G: Vec
    kalman_gain: list[Vec]
    S: list[Vec]
    lq_gain: list[Vec]
    lq_gain_steady: Vec
    H: tuple[Vec, ...] = ((1.0, 0.0, 0.0),)
    reference: int = 0
    precision: list[Vec] = field(default_factory=list)
    log_det: list[float] = field(default_factory=list)
    lq_from: int = 0

    def gain(self, k: int) -> Vec:
        """L_i(k)."""
        j = k - self.lq_from
        if j >= len(self.lq_gain):
            return self.lq_gain_steady
        return self.lq_gain[max(j, 0)]

    @property
    def n(self) -> int:
        """The state size."""
        return len(self.G)

    @property
    def p(self) -> int:
        """The number of measured outputs."""
        return len(self.H)

    @property
    def heading_model(self) -> bool:
        """Whether the model has the paper's shape: 3 states, the first measured alone and
        commanded (the written-out path of :func:`expected_report`)."""
        return self.n == 3 and self.H == ((1.0, 0.0, 0.0),) and self.reference == 0


def offline_model(Phi: Array, G: Array, Qd: Array, P0: Array, P: Array, S: Array,
                  lq_gain: Array, lq_gain_steady: Array,
                  H: Array = model.MEASUREMENT_MATRIX, reference: int = 0,
                  lq_from: int = 0) -> Model:
    """:class:`Model` from the offline sequences P_i(k|k) (T, n, n) and S_i(k) (T, p, p): the
    Kalman gain of tick k is the worker's, K = P⁻Hᵀ S⁻¹ with P⁻ = Φ P(k−1|k−1) Φᵀ + Q_d
    (P⁻ = P₀ at k = 0), computed with ``pac.core.kalman`` for every tick at once; the LQ
    gains ``lq_gain`` of ticks ``lq_from`` … (:attr:`Model.lq_from`)."""
    P_pred = np.concatenate([np.asarray(P0)[None], kalman.predict_covariance(P[:-1], Phi, Qd)])
    H = np.asarray(H, dtype=float)
    K = kalman.kalman_gain(P_pred, H, S)
    T, p = len(S), H.shape[0]

    def vec(a: Array) -> Vec:
        return tuple(float(v) for v in a.reshape(-1))

    precision: list[Vec] = []
    log_det: list[float] = []
    if p > 1:
        precision = [vec(a) for a in np.linalg.inv(S)]
        log_det = np.linalg.slogdet(S)[1].tolist()
    return Model(Phi=tuple(vec(row) for row in Phi), G=vec(G),
                 kalman_gain=[vec(k) for k in K], S=[vec(s) for s in S.reshape(T, p, p)],
                 lq_gain=[vec(L) for L in lq_gain], lq_gain_steady=vec(lq_gain_steady),
                 H=tuple(vec(row) for row in H), reference=reference, precision=precision,
                 log_det=log_det, lq_from=lq_from)


def hypothesis_model(sc: Scenario, theta: Sequence[float],
                     seq: bank.HypothesisSequences) -> Model:
    """The :class:`Model` of the hypothesis θ = ``theta`` of scenario ``sc`` (the values of
    its model's parameters) with its offline sequences ``seq``: what its worker runs and
    what fusion checks its reports with."""
    Phi, G = bank.discrete_model(sc, theta)
    return offline_model(Phi, G, bank.noise_covariance(sc), np.asarray(sc.P0, dtype=float),
                         seq.P, seq.S, seq.lq_gain, seq.lq_gain_steady,
                         bank.measurement_matrix(sc), sc.model.reference_index, seq.lq_from)


def control(m: Model, L: Sequence[float], x: Sequence[float], psi_cmd: float) -> float:
    """u_i = −L (x̂ − x_ref), x_ref = ψ_cmd on the reference state, 0 elsewhere."""
    r = m.reference
    acc = 0.0
    for j, (g, v) in enumerate(zip(L, x, strict=True)):
        acc += (v - psi_cmd) * g if j == r else v * g
    return -acc


def expected_report(m: Model, k: int, x_prev: Sequence[float], z: Sequence[float],
                    u_prev: float, psi_cmd: float) -> tuple[Vec, float, float]:
    """(x̂_i(k|k), ℓ_i(k), u_i(k)) of the filter that held ``x_prev`` = x̂_i(k−1|k−1) (at
    k = 0 the prior x̂₀), given z(k) (its p outputs), u(k−1) and ψ_cmd(k)."""
    if not m.heading_model:
        return _expected_report(m, k, x_prev, z, u_prev, psi_cmd)
    if k == 0:
        p0, p1, p2 = x_prev[0], x_prev[1], x_prev[2]
    else:
        (a, b, c), (d, e, f), (g, h, i) = m.Phi
        x0, x1, x2 = x_prev[0], x_prev[1], x_prev[2]
        p0 = a * x0 + b * x1 + c * x2 + m.G[0] * u_prev
        p1 = d * x0 + e * x1 + f * x2 + m.G[1] * u_prev
        p2 = g * x0 + h * x1 + i * x2 + m.G[2] * u_prev
    j = min(k, len(m.S) - 1)
    K, S = m.kalman_gain[j], m.S[j][0]
    nu = z[0] - p0  # H = [1, 0, 0]
    x = (p0 + K[0] * nu, p1 + K[1] * nu, p2 + K[2] * nu)
    loglik = -0.5 * (_LOG_2PI + math.log(S) + nu * nu / S)
    L = m.gain(k)
    u = -((x[0] - psi_cmd) * L[0] + x[1] * L[1] + x[2] * L[2])
    return x, loglik, u


def _expected_report(m: Model, k: int, x_prev: Sequence[float], z: Sequence[float],
                     u_prev: float, psi_cmd: float) -> tuple[Vec, float, float]:
    """:func:`expected_report` of a model of any n and p, the same equations in loops."""
    if k == 0:
        p = [float(v) for v in x_prev]
    else:
        p = []
        for row, g in zip(m.Phi, m.G, strict=True):
            acc = 0.0
            for a, v in zip(row, x_prev, strict=True):
                acc += a * v
            p.append(acc + g * u_prev)
    j = min(k, len(m.S) - 1)
    K = m.kalman_gain[j]
    if len(z) != m.p:
        raise ValueError(f"z = {z!r}: expected {m.p} entries (the model's outputs)")
    nus = []
    for row, zi in zip(m.H, z, strict=True):
        hx = 0.0
        for h, v in zip(row, p, strict=True):
            hx += h * v
        nus.append(zi - hx)
    if m.p == 1:
        nu, S = nus[0], m.S[j][0]
        x = tuple(v + g * nu for v, g in zip(p, K, strict=True))
        loglik = -0.5 * (_LOG_2PI + math.log(S) + nu * nu / S)
    else:
        q = m.p
        x = tuple(v + sum(K[i * q + a] * nus[a] for a in range(q)) for i, v in enumerate(p))
        W = m.precision[j]
        quad = sum(nus[a] * W[a * q + b] * nus[b] for a in range(q) for b in range(q))
        loglik = -0.5 * (q * _LOG_2PI + m.log_det[j] + quad)
    L = m.gain(k)
    return x, loglik, control(m, L, x, psi_cmd)
