"""The offline part of partitioned adaptive control (paper §V).

Per hypothesis θ_i: the discrete model (Φ_i, G_i), the Kalman gain, innovation variance and
covariance sequences, and the LQ gain sequence. None depends on a measurement, so they are
computed once and shared by every Monte Carlo run, every worker and the fusion service.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pac.core import Array, family, kalman, lqg, model
from pac.core.scenario import Scenario, Weight


@dataclass(frozen=True)
class FilterBank:
    """Offline quantities of F filters over S ticks. Models may vary in time (the "desired"
    filter knows J(t)); ``Phi[f, k]`` is the model over [k, k+1)."""

    Phi: Array  # (F, S, n, n)
    G: Array  # (F, S, n)
    kalman_gain: Array  # (F, S, n, p)
    S: Array  # (F, S, p, p) innovation covariance (eq. 9)
    P: Array  # (F, S, n, n) posterior covariance P(k|k)
    lq_gain: Array  # (F, S, n): u(k) = −L(k)(x̂(k|k) − x_ref(k))

    @property
    def loglik_offset(self) -> Array:
        """−½ ln det(2π S): the measurement-independent part of ℓ (eq. 7), (F, S)."""
        return kalman.loglik_offset(self.S)


def noise_covariance(sc: Scenario) -> Array:
    """Q_d = G Q Gᵀ of one tick (:func:`pac.core.family.noise_covariance`)."""
    return family.noise_covariance(sc)


def measurement_matrix(sc: Scenario) -> Array:
    """H (p, n): the measured combinations of the states, y = H x + v."""
    return np.array(sc.model.measurement, dtype=float)


def measurement_covariance(sc: Scenario) -> Array:
    """R (p, p) (:func:`pac.core.family.measurement_covariance`)."""
    return family.measurement_covariance(sc)


def weight_matrix(w: Weight, n: int) -> Array:
    """A cost weight as an n × n matrix: a scalar times the identity, or the matrix."""
    if isinstance(w, tuple):
        return np.array(w, dtype=float)
    out: Array = w * np.eye(n)
    return out


def lq_gains(sc: Scenario, Phi: Array, G: Array) -> Array:
    """LQ gains for models ``Phi (F, S, n, n)``, ``G (F, S, n)`` with the scenario's weights."""
    n = Phi.shape[-1]
    Wx = weight_matrix(sc.state_weight, n)
    if sc.horizon == "steady":
        # The gain of the model at tick 0, held: for open-ended deployments.
        L = lqg.steady_state_gain(Phi[:, 0], G[:, 0], Wx, sc.control_weight)
        return np.repeat(L[:, None, :], Phi.shape[1], axis=1)
    return lqg.finite_horizon_gains(Phi, G, Wx, sc.control_weight,
                                    weight_matrix(sc.terminal_weight, n))


def build(sc: Scenario, theta: Array) -> FilterBank:
    """Offline bank for filters whose parameters are ``theta (F, S, P)`` per tick (the
    model's parameters in order: J, C for the paper's)."""
    theta = np.asarray(theta, dtype=float)
    F, S, P = theta.shape
    # Discretize each distinct θ once; most filters are time-invariant.
    rows, inverse = np.unique(theta.reshape(-1, P), axis=0, return_inverse=True)
    Phi_u, G_u = model.discretize_zoh(*family.models(sc, rows), sc.dt)
    inverse = inverse.reshape(F, S)
    Phi, G = Phi_u[inverse], G_u[inverse]
    gain, S_, P_ = kalman.covariance_sequence(
        Phi, noise_covariance(sc), measurement_matrix(sc), measurement_covariance(sc),
        np.array(sc.P0)
    )
    return FilterBank(Phi=Phi, G=G, kalman_gain=gain, S=S_, P=P_, lq_gain=lq_gains(sc, Phi, G))


def hypothesis_parameters(sc: Scenario, only: int | None = None) -> Array:
    """θ of every hypothesis (or of hypothesis ``only``), held over all ticks: shape
    (H, S, P) (or (1, S, P))."""
    hyps = sc.hypotheses if only is None else sc.hypotheses[only:only + 1]
    theta = np.array([h.theta for h in hyps], dtype=float)
    return np.repeat(theta[:, None, :], sc.steps, axis=1)


def hypothesis_bank(sc: Scenario, only: int | None = None) -> FilterBank:
    """The bank of the scenario's hypotheses (what the workers run), or of hypothesis
    ``only`` alone (the same rows: every filter's recursion is its own)."""
    return build(sc, hypothesis_parameters(sc, only))


def step_inputs(n: int, p: int = 1) -> int:
    """Inputs of the engine's per-tick affine map: [x̂(k−1) (n), u(k−1), z(k) (p), 1]."""
    return n + p + 2


def step_outputs(n: int, p: int = 1) -> int:
    """Outputs of the engine's per-tick affine map: [x̂(k|k) (n), ν(k) (p), u_i(k)]."""
    return n + p + 1


#: The paper's model's map sizes (n = 3, p = 1).
STEP_INPUTS, STEP_OUTPUTS = step_inputs(3), step_outputs(3)


def affine_step_maps(fb: FilterBank, x_ref: Array, x0_hat: Array, H: Array) -> Array:
    """One tick of every filter as an affine map, ``M (S, F, n + p + 2, n + p + 1)`` on row
    vectors.

    With the gains fixed offline, a tick — predict with u(k−1) (skipped at k = 0, where
    x̂⁻ = x̂0), innovation ν = z − H x̂⁻ (eq. 8), update, control u_i = −L_i(x̂ − x_ref) — is
    affine in (x̂(k−1), u(k−1), z(k)). The map is obtained by evaluating those same kalman and
    lqg functions on the unit inputs, so the engine runs the paper's equations as one small
    matrix product per tick and filter.
    """
    F, S, n = fb.Phi.shape[:3]
    p = H.shape[0]
    ins = step_inputs(n, p)
    basis = np.eye(ins)  # rows: the unit inputs; the last is the constant 1
    xb, ub, zb, cb = basis[:, :n], basis[:, n], basis[:, n + 1:n + 1 + p], basis[:, -1]
    # Filter-major, time-major stacks of the input rows: (S, F, ins, ·)
    Phi = np.moveaxis(fb.Phi, 1, 0)
    G = np.moveaxis(fb.G, 1, 0)[:, :, None, :]
    gain = np.moveaxis(fb.kalman_gain, 1, 0)[:, :, None, :, :]
    L = np.moveaxis(fb.lq_gain, 1, 0)
    x_pred = np.empty((S, F, ins, n))
    # Φ[k−1] predicts into tick k; the constant input carries x̂0 at k = 0.
    x_pred[1:] = kalman.predict_mean(xb, Phi[:-1], G[:-1], ub)
    x_pred[0] = cb[:, None] * x0_hat
    nu = kalman.innovation(zb, x_pred, H)
    x_upd = kalman.update_mean(x_pred, gain, nu)
    u = lqg.control(x_upd, L, cb[:, None] * x_ref[:, None, None, :])
    M = np.empty((S, F, ins, step_outputs(n, p)))
    M[..., :n], M[..., n:n + p], M[..., n + p] = x_upd, nu, u
    return M


@dataclass(frozen=True)
class HypothesisSequences:
    """The offline quantities of one hypothesis at any tick, past the scenario's end too.

    Beyond the horizon an open-ended deployment keeps going: the covariance recursion runs on
    until it has converged to rounding (its last value then holds; a filter that keeps
    recursing stays on it) and the control uses the steady-state DARE gain.
    """

    P: Array  # (T, n, n) P_i(k|k), T >= S ticks: the scenario's and on to convergence
    S: Array  # (T, p, p) innovation covariance S_i(k) (eq. 9)
    lq_gain: Array  # (S, n) L_i(k), finite horizon (eq. 4)
    lq_gain_steady: Array  # (n,) the DARE gain

    def covariance(self, k: int) -> Array:
        """P_i(k|k)."""
        return self.P[min(k, len(self.P) - 1)]

    def innovation_variance(self, k: int) -> Array:
        """S_i(k) = H P_i(k|k−1) Hᵀ + R (p, p)."""
        return self.S[min(k, len(self.S) - 1)]

    def gain(self, k: int) -> Array:
        """L_i(k): u_i(k) = −L_i(k)(x̂_i(k|k) − x_ref(k))."""
        return self.lq_gain[k] if k < len(self.lq_gain) else self.lq_gain_steady


#: The covariance recursion has converged when one tick changes P by at most this, relative.
CONVERGED_RTOL = 1e-15
MAX_EXTRA_TICKS = 100_000


def converged_tail(P_last: Array, Phi: Array, Qd: Array, R: Array,
                   H: Array = model.MEASUREMENT_MATRIX) -> tuple[Array, Array]:
    """The covariance recursion of a time-invariant model continued from ``P_last`` until one
    tick changes it by at most :data:`CONVERGED_RTOL` (about 100 ticks for sim1's bank):
    ``(P (T, n, n), S (T, p, p))`` of the ticks after ``P_last``."""
    Ps, Ss = [], []
    P = P_last
    for _ in range(MAX_EXTRA_TICKS):
        _, S, P_next = kalman.covariance_update(kalman.predict_covariance(P, Phi, Qd), H, R)
        Ps.append(P_next)
        Ss.append(S)
        done = np.max(np.abs(P_next - P)) <= CONVERGED_RTOL * np.max(np.abs(P_next))
        P = P_next
        if done:
            break
    n, p = P_last.shape[-1], H.shape[0]
    return np.array(Ps).reshape(-1, n, n), np.array(Ss).reshape(-1, p, p)


def hypothesis_sequences(sc: Scenario, only: int | None = None) -> list[HypothesisSequences]:
    """:class:`HypothesisSequences` of every hypothesis of the scenario, in bank order, or
    ``[that of hypothesis only]`` (a worker needs its own: a 64-bank costs each worker
    about 3 s of CPU at start-up, its own row 1/64 of it)."""
    fb = hypothesis_bank(sc, only)
    n = fb.Phi.shape[-1]
    steady = lqg.steady_state_gain(fb.Phi[:, 0], fb.G[:, 0], weight_matrix(sc.state_weight, n),
                                   sc.control_weight)
    out = []
    for i in range(fb.Phi.shape[0]):
        P_tail, S_tail = converged_tail(fb.P[i, -1], fb.Phi[i, -1], noise_covariance(sc),
                                        measurement_covariance(sc), measurement_matrix(sc))
        out.append(HypothesisSequences(P=np.concatenate([fb.P[i], P_tail]),
                                       S=np.concatenate([fb.S[i], S_tail]),
                                       lq_gain=fb.lq_gain[i], lq_gain_steady=steady[i]))
    return out


def discrete_model(sc: Scenario, theta: Sequence[float]) -> tuple[Array, Array]:
    """(Φ (n, n), G (n,)) of the hypothesis θ = ``theta``: its family's model discretized at
    dt (the rows :func:`build` discretizes)."""
    Phi, G = model.discretize_zoh(*family.models(sc, np.array([theta], dtype=float)), sc.dt)
    return Phi[0], G[0]
