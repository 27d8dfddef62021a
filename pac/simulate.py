"""The in-process engine: partitioned adaptive control vectorized over Monte Carlo runs.

Every Monte Carlo run is a row of a batch and every filter a column, so one tick of the whole
experiment is a handful of array operations (paper §III, DESIGN §4 for the timing convention):

* plant: z(k) = H x(k) + v(k); x(k+1) = Φ_true(k) x(k) + G_true(k) u(k) + w(k)
* bank: Kalman step of each hypothesis with u(k−1) and z(k), innovation log-likelihood ℓ_i(k)
* fusion: log-domain Bayes (eq. 6) with the floor; u(k) = Σ p_i u_i(k) (eq. 5)
* actuator: with the scenario's ``u_max`` the plant, the filters' next prediction and the
  eq. (4) cost all see the applied u(k) = clip(u, −u_max, u_max) (:func:`pac.model.saturate`)

Besides the H hypotheses the bank carries two reference filters on the same measurements: the
"desired" one knows the true J(t) (the paper's desired control), the "nominal" one is designed
for J0 alone. With ``compare=True`` two more copies of every run, on the same noise, close the
loop with the desired and with the nominal control, so the eq. (4) cost of the three
controllers can be compared.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac import bank as bank_mod
from pac import kalman, model, partition
from pac.scenario import Scenario

Array = NDArray[np.float64]
CONTROLLERS = ("adaptive", "desired", "nominal")
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class Noise:
    """Random draws of M runs: initial state, plant noise and measurement noise."""

    x0: Array  # (M, 3)
    w: Array  # (M, S, 3) enters x(k+1)
    v: Array  # (M, S) enters z(k)


def draw_noise(sc: Scenario, seed: int, runs: int | range) -> Noise:
    """Noise of the given runs. Run m of seed s always draws the same numbers (its generator is
    seeded with ``[s, m]``), whatever the number of runs: the distributed plant with run 0
    replays run 0 of ``pac simulate`` exactly."""
    runs = range(runs) if isinstance(runs, int) else runs
    S = sc.steps
    P0_sqrt = _psd_sqrt(np.array(sc.P0))
    x0, w, v = np.empty((len(runs), 3)), np.empty((len(runs), S, 3)), np.empty((len(runs), S))
    for i, m in enumerate(runs):
        rng = np.random.default_rng([seed, m])
        x0[i] = np.asarray(sc.x0_hat) + P0_sqrt @ rng.standard_normal(3)
        w[i] = np.sqrt(sc.Q) * rng.standard_normal(S)[:, None] * model.NOISE_INPUT
        v[i] = np.sqrt(sc.R) * rng.standard_normal(S)
    return Noise(x0, w, v)


def _psd_sqrt(P: Array) -> Array:
    vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
    out: Array = vecs @ np.diag(np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T
    return out


def reference_parameters(sc: Scenario) -> tuple[Array, Array]:
    """(J, C) per tick of the bank plus the desired (true J(t)) and nominal (J0) filters:
    shapes (H + 2, S)."""
    J_h, C_h = bank_mod.hypothesis_parameters(sc)
    J_true, C_true = sc.true_parameters()
    J = np.vstack([J_h, J_true, np.full(sc.steps, sc.J_nominal)])
    C = np.vstack([C_h, C_true, np.full(sc.steps, sc.C)])
    return J, C


@functools.lru_cache(maxsize=8)
def reference_bank(sc: Scenario) -> bank_mod.FilterBank:
    """Offline sequences of the H hypotheses plus the desired and nominal filters, computed
    once per scenario and shared by every call (paper §V). Treat the arrays as read-only."""
    return bank_mod.build(sc, *reference_parameters(sc))


@functools.lru_cache(maxsize=8)
def step_maps(sc: Scenario) -> Array:
    """Every reference-bank filter's tick as one affine map on [x̂(k−1), u(k−1), z(k), 1]
    (see :func:`pac.bank.affine_step_maps`), cached per scenario."""
    return bank_mod.affine_step_maps(
        reference_bank(sc), command_reference(sc), np.asarray(sc.x0_hat, dtype=float)
    )


def command_reference(sc: Scenario) -> Array:
    """x_ref(k) = [ψ_cmd(k), 0, 0] for every tick: (S, 3)."""
    x_ref = np.zeros((sc.steps, 3))
    x_ref[:, 0] = sc.psi_cmd()
    return x_ref


@dataclass
class Simulation:
    """Arrays of DESIGN §6 (``runs.npz``) and the summary (``summary.json``)."""

    arrays: dict[str, Array]
    summary: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, key: str) -> Array:
        return self.arrays[key]


def simulate(
    sc: Scenario,
    mc: int = 100,
    seed: int = 0,
    *,
    compare: bool = True,
    progress: ProgressFn | None = None,
) -> Simulation:
    """Run ``mc`` Monte Carlo runs of the scenario; returns the arrays and summary of §6."""
    if mc < 1:
        raise ValueError(f"mc = {mc!r}: need at least one run")
    started = time.perf_counter()
    S, H = sc.steps, len(sc.hypotheses)
    n_ctrl = len(CONTROLLERS) if compare else 1
    B = n_ctrl * mc
    Hm, R = model.MEASUREMENT_MATRIX, sc.R

    fb = reference_bank(sc)  # F = H + 2 filters: bank, desired, nominal
    i_des, i_nom = H, H + 1
    Phi_true, G_true = fb.Phi[i_des], fb.G[i_des]
    noise = draw_noise(sc, seed, mc)
    x0 = np.tile(noise.x0, (n_ctrl, 1))
    w = np.tile(noise.w, (n_ctrl, 1, 1))
    v = np.tile(noise.v, (n_ctrl, 1))
    x_ref = command_reference(sc)
    psi_cmd = x_ref[:, 0].copy()

    M = step_maps(sc)
    S_k = np.ascontiguousarray(fb.S.T)[:, :H, None]  # (S, H, 1) innovation variances

    x = x0.copy()  # true state (B, 3)
    r = np.zeros((H + 2, B, bank_mod.STEP_INPUTS))  # filter inputs, filter-major (F, B, 6)
    r[..., 5] = 1.0
    logp = partition.uniform_log_prior(H, (B,))
    x_all = np.empty((B, S + 1, 3))
    u_all = np.empty((B, S))
    z_out = np.empty((mc, S))
    u_des_out = np.empty((mc, S))
    x_hat_out = np.empty((mc, S, 3))
    post_out = np.empty((mc, S, H))
    report_every = max(1, S // 100)

    for k in range(S):
        x_all[:, k] = x
        z = x @ Hm + v[:, k]
        r[..., 4] = z
        out = r @ M[k]  # (F, B, 5): x̂(k|k), ν(k), u_i(k) of every filter
        xf, nu, uf = out[..., :3], out[..., 3], out[..., 4]
        ll = kalman.innovation_loglik(nu[:H], S_k[k])  # (H, B), eq. (7)
        logp = partition.posterior_update(
            logp, ll.T, floor=sc.floor, switch_probability=sc.switch_probability
        )
        p = np.exp(logp)  # (B, H)
        u = partition.fuse_control(p, uf[:H].T)
        if compare:
            u[mc : 2 * mc] = uf[i_des, mc : 2 * mc]
            u[2 * mc :] = uf[i_nom, 2 * mc :]
        u = model.saturate(u, sc.u_max)  # the applied control of every closed loop
        u_all[:, k] = u
        r[..., :3] = xf
        r[..., 3] = u
        z_out[:, k] = z[:mc]
        u_des_out[:, k] = model.saturate(uf[i_des, :mc], sc.u_max)
        post_out[:, k] = p[:mc]
        x_hat_out[:, k] = np.einsum("bh,hbi->bi", p[:mc], xf[:H, :mc])
        x = kalman.predict_mean(x, Phi_true[k], G_true[k], u) + w[:, k]
        if progress is not None and (k % report_every == 0 or k == S - 1):
            progress(k + 1, S)
    x_all[:, S] = x

    h_model = fb.Phi[:H, 0], fb.G[:H, 0]
    arrays: dict[str, Array] = {
        "t": sc.t,
        "z": z_out,
        "u": u_all[:mc],
        "u_desired": u_des_out,
        "x_true": x_all[:mc, :S],
        "x_hat": x_hat_out,
        "posterior": post_out,
        "J_true": sc.true_parameters()[0],
        "psi_cmd": psi_cmd,
        "Phi": h_model[0],
        "G": h_model[1],
        "Qd": bank_mod.noise_covariance(sc),
        "R": np.array(R),
        "Hm": Hm.copy(),
        "x0_hat": np.asarray(sc.x0_hat, dtype=float),
        "P0": np.array(sc.P0),
        "floor": np.array(sc.floor),
        "gains": fb.lq_gain[:H],
    }
    costs = {
        name: lq_cost(sc, x_all[i * mc : (i + 1) * mc], u_all[i * mc : (i + 1) * mc], x_ref)
        for i, name in enumerate(CONTROLLERS[:n_ctrl])
    }
    from pac.summary import summarize  # local: summary imports this module's types

    wall = time.perf_counter() - started
    return Simulation(arrays, summarize(sc, arrays, engine="inprocess", mc=mc, seed=seed,
                                         wall_s=wall, costs=costs))


def lq_cost(sc: Scenario, x: Array, u: Array, x_ref: Array) -> Array:
    """Realized eq. (4) cost of each run: Σ_k (eᵀ W_x e + w_u u²) + e(S)ᵀ W_f e(S), e = x − x_ref.

    ``x (M, S + 1, 3)`` includes the terminal state; x_ref(S) = x_ref(S − 1). ``u (M, S)`` is
    the applied control, i.e. already saturated by the scenario's ``u_max``
    (:func:`pac.model.saturate`; the engine's ``u`` and the plant's record both are)."""
    e = x - np.vstack([x_ref, x_ref[-1:]])
    running = sc.state_weight * np.sum(e[:, :-1] ** 2, axis=(1, 2)) + sc.control_weight * np.sum(
        u**2, axis=1
    )
    out: Array = running + sc.terminal_weight * np.sum(e[:, -1] ** 2, axis=1)
    return out


def desired_control(sc: Scenario, z: Array, u: Array) -> Array:
    """The desired control (the LQG of a filter that knows J(t)) on given measurements and
    applied controls, ``z, u (M, S)`` → ``(M, S)``: what the engine computes inline, for a
    trajectory recorded elsewhere (a distributed run). Same offline map, same arithmetic,
    and, like the engine's, saturated by the scenario's ``u_max``: what the desired
    controller would apply."""
    H = len(sc.hypotheses)
    M_des = step_maps(sc)[:, H]  # (S, 6, 5): the desired filter's affine tick
    z = np.atleast_2d(z)
    u = np.atleast_2d(u)
    r = np.zeros((z.shape[0], bank_mod.STEP_INPUTS))
    r[:, 5] = 1.0
    out = np.empty_like(z)
    for k in range(z.shape[1]):
        r[:, 4] = z[:, k]
        o = r @ M_des[k]
        out[:, k] = model.saturate(o[:, 4], sc.u_max)
        r[:, :3] = o[:, :3]
        r[:, 3] = u[:, k]
    return out
