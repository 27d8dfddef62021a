"""The in-process engine as it was before the per-tick precomputation (issue 8, item 6), kept
here only as the baseline ``bench_engine.py`` times the engine against in the same process.

A copy of ``pac.engine.simulate.simulate`` (minus its progress callback) and
``pac.engine.simulate.draw_noise`` of that version (commit b6b757e): one ``r @ M[k]`` per tick, then
the likelihood, the log-domain posterior, the fusion and the plant through the general ``pac``
functions, ≈ 40 numpy calls per tick.
"""

from __future__ import annotations

import time

import numpy as np

from pac.core import bank as bank_mod
from pac.core import kalman, model, partition
from pac.core.scenario import Scenario
from pac.engine.result import Simulation
from pac.engine.simulate import (
    CONTROLLERS,
    Array,
    Noise,
    _psd_sqrt,
    command_reference,
    lq_cost,
    reference_bank,
    step_maps,
)


def draw_noise(sc: Scenario, seed: int, runs: int | range) -> Noise:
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


def simulate(sc: Scenario, mc: int = 100, seed: int = 0, *, compare: bool = True) -> Simulation:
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
    from pac.engine.summary import summarize

    wall = time.perf_counter() - started
    return Simulation(arrays, summarize(sc, arrays, engine="inprocess", mc=mc, seed=seed,
                                         wall_s=wall, costs=costs))
