"""The offline part of partitioned adaptive control (paper §V).

Per hypothesis θ_i: the discrete model (Φ_i, G_i), the Kalman gain, innovation variance and
covariance sequences, and the LQ gain sequence. None depends on a measurement, so they are
computed once and shared by every Monte Carlo run, every worker and the fusion service.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pac.core import Array, family, kalman, lqg, model
from pac.core.scenario import Hypothesis, Scenario, Weight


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

    A hypothesis's model is time-invariant, so its recursions converge: the covariance
    recursion forward from P₀ (about 120 ticks for sim1's bank) and the Riccati recursion
    backward from the terminal weight (about 270 ticks). Each runs until one tick changes its
    matrix by at most :data:`CONVERGED_RTOL` (relative: rounding) and its value then holds
    — P_i(k|k) and S_i(k) after the last tick kept, L_i(k) before the first — so a bank
    costs the same for a run of a minute or of a day. Past the horizon the control uses the
    steady-state DARE gain.
    """

    P: Array  # (T, n, n) P_i(k|k) for k < T; the last holds after
    S: Array  # (T, p, p) innovation covariance S_i(k) (eq. 9); the last holds after
    lq_gain: Array  # (m, n) L_i(k) of ticks steps − m … steps − 1 (eq. 4); the first holds before
    lq_gain_steady: Array  # (n,) the DARE gain, past the horizon
    steps: int  # the horizon: the scenario's ticks

    @property
    def lq_from(self) -> int:
        """The tick of ``lq_gain[0]``, the gain of every tick before it too."""
        return self.steps - len(self.lq_gain)

    def covariance(self, k: int) -> Array:
        """P_i(k|k)."""
        return self.P[min(k, len(self.P) - 1)]

    def reported_covariances(self) -> list[tuple[tuple[float, ...], ...]]:
        """P_i(k|k) of each tick of :attr:`P` as a report carries it: symmetrized, n rows of
        n floats (docs/protocol.md §6.3), the same bytes for the worker that sends it and the
        replica that checks it."""
        sym = 0.5 * (self.P + self.P.transpose(0, 2, 1))
        return [tuple(tuple(row) for row in P) for P in sym.tolist()]

    def innovation_variance(self, k: int) -> Array:
        """S_i(k) = H P_i(k|k−1) Hᵀ + R (p, p)."""
        return self.S[min(k, len(self.S) - 1)]

    def gain(self, k: int) -> Array:
        """L_i(k): u_i(k) = −L_i(k)(x̂_i(k|k) − x_ref(k))."""
        if k >= self.steps:
            return self.lq_gain_steady
        return self.lq_gain[max(0, k - self.lq_from)]


#: A recursion has converged when one tick changes its matrix by at most this, relative.
CONVERGED_RTOL = 1e-15
#: Ticks past the horizon a covariance recursion that does not converge is carried on.
MAX_EXTRA_TICKS = 100_000


def _stationary(new: Array, old: Array) -> NDArray[np.bool_]:
    """Per filter of a stack (F, n, n): whether one tick changed it by at most
    :data:`CONVERGED_RTOL` of its largest entry."""
    out: NDArray[np.bool_] = (np.max(np.abs(new - old), axis=(-2, -1))
                              <= CONVERGED_RTOL * np.max(np.abs(new), axis=(-2, -1)))
    return out


def converged_covariances(Phi: Array, Qd: Array, H: Array, R: Array, P0: Array,
                          steps: int) -> list[tuple[Array, Array]]:
    """``(P (T_i, n, n), S (T_i, p, p))`` of each time-invariant model ``Phi (F, n, n)``: the
    recursion of :func:`pac.core.kalman.covariance_sequence` (the same operations, so the
    same values) from P₀ at tick 0 up to the first tick T_i − 1 that changed P by at most
    :data:`CONVERGED_RTOL` (at most ``steps`` + :data:`MAX_EXTRA_TICKS` ticks), vectorized
    over the stack."""
    F, n = Phi.shape[0], Phi.shape[-1]
    Ps: list[Array] = []
    Ss: list[Array] = []
    end = np.full(F, -1)  # the last tick kept, per filter (−1: still changing)
    P = np.broadcast_to(P0, (F, n, n)).copy()
    for k in range(steps + MAX_EXTRA_TICKS):
        P_pred = kalman.predict_covariance(P, Phi, Qd) if k > 0 else P
        _, S, P_new = kalman.covariance_update(P_pred, H, R)
        if k > 0:
            end[(end < 0) & _stationary(P_new, P)] = k
        Ps.append(P_new)
        Ss.append(S)
        P = P_new
        if np.all(end >= 0):
            break
    P_all, S_all = np.stack(Ps, axis=1), np.stack(Ss, axis=1)
    last = np.where(end < 0, len(Ps) - 1, end)
    return [(P_all[i, :last[i] + 1], S_all[i, :last[i] + 1]) for i in range(F)]


def converged_lq_gains(Phi: Array, G: Array, state_weight: Array, control_weight: float,
                       terminal_weight: Array, steps: int) -> list[Array]:
    """L_i(k) (m_i, n) of ticks steps − m_i … steps − 1 for each time-invariant model ``Phi
    (F, n, n)``, ``G (F, n)``: the backward recursion of
    :func:`pac.core.lqg.finite_horizon_gains` (the same step, so the same values) from the
    terminal weight down to the first tick whose Riccati matrix changed by at most
    :data:`CONVERGED_RTOL` (its gain then holds for every tick before), vectorized over the
    stack."""
    F, n = Phi.shape[0], Phi.shape[-1]
    Ls: list[Array] = []
    first = np.full(F, -1)  # the first tick kept, per filter (−1: still changing)
    Sk = np.broadcast_to(terminal_weight, (F, n, n)).copy()
    for k in range(steps - 1, -1, -1):
        L_k, S_prev = lqg.riccati_step(Sk, Phi, G, state_weight, control_weight)
        first[(first < 0) & _stationary(S_prev, Sk)] = k
        Ls.append(L_k)
        Sk = S_prev
        if np.all(first >= 0):
            break
    L_all = np.stack(Ls[::-1], axis=1)  # ticks steps − len(Ls) … steps − 1
    start = steps - len(Ls)
    return [L_all[i, max(int(f), start) - start:] for i, f in enumerate(first)]


def hypothesis_sequences(sc: Scenario, only: int | None = None) -> list[HypothesisSequences]:
    """:class:`HypothesisSequences` of every hypothesis of the scenario, in bank order, or
    ``[that of hypothesis only]``: what a worker runs and fusion checks it with (the same
    values, whichever of the two computes them and for how many hypotheses at once). Their
    cost does not grow with the scenario's ticks: both recursions stop where they converge
    (docs/benchmarks.md, "Start-up: offline sequences that converge")."""
    hyps = sc.hypotheses if only is None else sc.hypotheses[only:only + 1]
    theta = np.array([h.theta for h in hyps], dtype=float)
    Phi, G = model.discretize_zoh(*family.models(sc, theta), sc.dt)
    n = Phi.shape[-1]
    Wx = weight_matrix(sc.state_weight, n)
    steady = lqg.steady_state_gain(Phi, G, Wx, sc.control_weight)
    covariances = converged_covariances(Phi, noise_covariance(sc), measurement_matrix(sc),
                                        measurement_covariance(sc),
                                        np.array(sc.P0, dtype=float), sc.steps)
    if sc.horizon == "steady":  # the gain of the model, held (as lq_gains)
        gains = [L[None] for L in steady]
    else:
        gains = converged_lq_gains(Phi, G, Wx, sc.control_weight,
                                   weight_matrix(sc.terminal_weight, n), sc.steps)
    return [HypothesisSequences(P=P, S=S, lq_gain=L, lq_gain_steady=Ls, steps=sc.steps)
            for (P, S), L, Ls in zip(covariances, gains, steady, strict=True)]


def sequences_of(sc: Scenario, hyps: Sequence[Hypothesis]) -> list[HypothesisSequences]:
    """:func:`hypothesis_sequences` of ``hyps`` under the scenario (hypotheses of its bank,
    a moving bank's newcomers, those a worker process hosts): each equals its row of the
    bank's, every recursion stopping on its own."""
    return hypothesis_sequences(dataclasses.replace(sc, hypotheses=tuple(hyps)))


def discrete_model(sc: Scenario, theta: Sequence[float]) -> tuple[Array, Array]:
    """(Φ (n, n), G (n,)) of the hypothesis θ = ``theta``: its family's model discretized at
    dt (the rows :func:`build` discretizes)."""
    Phi, G = model.discretize_zoh(*family.models(sc, np.array([theta], dtype=float)), sc.dt)
    return Phi[0], G[0]
