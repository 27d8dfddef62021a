"""The in-process engine's closed loops: partitioned adaptive control vectorized over Monte
Carlo runs (the entry is :func:`pac.engine.simulate.simulate`).

Every Monte Carlo run is a row of a batch and every filter a column, so one tick of the whole
experiment is a handful of array operations (paper §III, docs/architecture.md §4 for the timing
convention):

* plant: z(k) = H x(k) + v(k); x(k+1) = Φ_true(k) x(k) + G_true(k) u(k) + w(k)
* bank: Kalman step of each hypothesis with u(k−1) and z(k), innovation log-likelihood ℓ_i(k)
* fusion: log-domain Bayes (eq. 6) with the floor; u(k) = Σ p_i u_i(k) (eq. 5)
* actuator: with the scenario's ``u_max`` the plant, the filters' next prediction and the
  eq. (4) cost all see the applied u(k) = clip(u, −u_max, u_max) (:func:`pac.core.model.saturate`)

Besides the H hypotheses the bank carries two reference filters on the same measurements:
``known_J`` knows the true J(t) (the paper's desired control, ``u_desired``), ``nominal_J0`` is
designed for J0 alone. With ``compare=True`` two more copies of every run, on the same noise,
close the loop with the known_J and with the nominal_J0 control, so the eq. (4) cost of the
three controllers can be compared. The noise, the per-tick arrays and the costs are what
the moving bank's engine (:mod:`pac.engine.moving_bank`) and the plant share with it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pac.core import Array, family, kalman, model, partition, scenario
from pac.core import bank as bank_mod
from pac.core.scenario import Scenario
from pac.engine import outputs

#: The closed loops whose eq. (4) costs ``summary.json`` compares (docs/outputs.md).
CONTROLLERS = ("adaptive", "known_J", "nominal_J0")
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class Noise:
    """Random draws of M runs: initial state, plant noise and measurement noise."""

    x0: Array  # (M, n)
    w: Array  # (M, S, n) enters x(k+1): G w(k)
    v: Array  # (M, S, p) enters z(k)


def draw_noise(sc: Scenario, seed: int, runs: int | range) -> Noise:
    """Noise of the given runs. Run m of seed s always draws the same numbers (its generator is
    seeded with ``[s, m]``), whatever the number of runs: the distributed plant with run 0
    replays run 0 of ``pac simulate`` exactly."""
    runs = range(runs) if isinstance(runs, int) else runs
    S, d, p = sc.steps, sc.model.n, sc.model.p
    G = bank_mod.family.noise_input(sc)
    q = G.shape[1]
    # Per run, one draw of n + (q + p) S standard normals: the same stream as drawing x0, w, v
    # in turn
    n = np.stack([np.random.default_rng([seed, m]).standard_normal(d + (q + p) * S)
                  for m in runs])
    x0 = np.asarray(sc.x0_hat) + n[:, :d] @ psd_sqrt(np.array(sc.P0)).T
    if q == 1 and sc.Q_matrix is None:  # the paper's: scalar noise on one channel
        w = np.sqrt(sc.Q) * n[:, d : d + S, None] * G[:, 0]
    else:
        Qc = (np.sqrt(sc.Q) * np.eye(q) if sc.Q_matrix is None
              else psd_sqrt(np.array(sc.Q_matrix)))
        w = n[:, d : d + q * S].reshape(len(runs), S, q) @ Qc.T @ G.T
    if sc.R_matrix is None:  # a variance per output (the paper's: one output)
        v = np.sqrt(sc.R) * n[:, d + q * S :].reshape(len(runs), S, p)
    else:
        v = n[:, d + q * S :].reshape(len(runs), S, p) @ psd_sqrt(np.array(sc.R_matrix)).T
    return Noise(x0, w, v)


def psd_sqrt(P: Array) -> Array:
    vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
    out: Array = vecs @ np.diag(np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T
    return out


def reference_parameters(sc: Scenario) -> Array:
    """θ per tick of the bank plus the known_J (the true θ(t)) and nominal_J0 (the nominal
    θ: J0 and C for the paper's model) filters: shape (H + 2, S, P)."""
    nominal = np.broadcast_to(np.array(sc.model.nominal, dtype=float), sc.true_theta().shape)
    return np.concatenate([bank_mod.hypothesis_parameters(sc), sc.true_theta()[None],
                           nominal[None]])


@functools.lru_cache(maxsize=8)
def reference_bank(sc: Scenario) -> bank_mod.FilterBank:
    """Offline sequences of the H hypotheses plus the desired and nominal filters, computed
    once per scenario and shared by every call (paper §V). Treat the arrays as read-only."""
    return bank_mod.build(sc, reference_parameters(sc))


@functools.lru_cache(maxsize=8)
def step_maps(sc: Scenario) -> Array:
    """Every reference-bank filter's tick as one affine map on [x̂(k−1), u(k−1), z(k), 1]
    (see :func:`pac.core.bank.affine_step_maps`), cached per scenario."""
    return bank_mod.affine_step_maps(
        reference_bank(sc), command_reference(sc), np.asarray(sc.x0_hat, dtype=float),
        bank_mod.measurement_matrix(sc))


def command_reference(sc: Scenario) -> Array:
    """x_ref(k): the command ψ_cmd(k) on the model's reference state (the heading for the
    paper's model), 0 on the others, for every tick: (S, n)."""
    x_ref = np.zeros((sc.steps, sc.model.n))
    x_ref[:, sc.model.reference_index] = sc.psi_cmd()
    return x_ref


@dataclass(frozen=True)
class TickArrays:
    """Everything a tick of the engine needs that depends on no measurement, indexed by tick
    and computed once per scenario (paper §V): the loop itself only does the arithmetic that
    involves z(k)."""

    step: Array  # (S, F, n + p + 1, n + p + 2) every filter's affine tick (step_maps), on columns
    plant: Array  # (S, n, n + 1) the true model: x(k+1) = plant[k] @ [x(k); u(k)] + w(k)
    #: (S, H, 1) 1 / (2 S_i(k)): q_i = ν_i² / (2 S_i) (eq. 7); p > 1: (S, H, p, p) ½ S_i(k)⁻¹,
    #: q_i = ν_iᵀ (½ S_i⁻¹) ν_i
    half_precision: Array
    norm: Array  # (S, H, 1) g_i = det(2π S_i(k))^(−½): e^ℓ_i = g_i e^(−q_i) (eq. 7)
    log_norm: Array  # (S, H, 1) ln g_i


@functools.lru_cache(maxsize=8)
def tick_arrays(sc: Scenario) -> TickArrays:
    """:class:`TickArrays` of the scenario, cached. Treat the arrays as read-only."""
    fb = reference_bank(sc)
    H, n = len(sc.hypotheses), sc.model.n
    basis = np.eye(n + 1)  # unit inputs [x (n), u]
    Phi_true, G_true = fb.Phi[H], fb.G[H]  # the desired filter's model is the true one
    plant = kalman.predict_mean(basis[:, :n], Phi_true, G_true[:, None, :], basis[:, n])
    half = kalman.half_precision(np.ascontiguousarray(np.swapaxes(fb.S[:H], 0, 1)))
    log_norm = np.ascontiguousarray(fb.loglik_offset[:H].T)[..., None]
    return TickArrays(step=np.ascontiguousarray(np.swapaxes(step_maps(sc), -1, -2)),
                      plant=np.ascontiguousarray(np.swapaxes(plant, -1, -2)),
                      half_precision=half[..., 0] if sc.model.p == 1 else half,
                      norm=np.exp(log_norm), log_norm=log_norm)


#: The true trajectory x (M, S + 1, n) and applied control u (M, S) of one closed loop.
Loop = tuple[Array, Array]


def measured_state(h: Array) -> int | None:
    """The state a row ``h (n,)`` of H measures alone with weight 1 (the heading for the
    paper's model), whose value is then z − v itself; None when the row mixes states."""
    ones = np.flatnonzero(h)
    return int(ones[0]) if ones.size == 1 and h[ones[0]] == 1.0 else None


def measurement(H: Array, x: Array) -> Array:
    """H x of states ``x (..., n, B)`` (the states on the second-to-last axis): (..., p, B)."""
    rows = []
    for h in H:
        i = measured_state(h)
        rows.append(x[..., i, :] if i is not None else np.einsum("i,...ib->...b", h, x))
    return np.stack(rows, axis=-2)


def measurements_array(z: Array) -> Array:
    """The runs' measurements ``z (S, p, M)`` as ``runs.npz`` holds them: ``(M, S)`` for one
    output (the paper's), ``(M, S, p)`` for several."""
    return np.ascontiguousarray(z[:, 0].T if z.shape[1] == 1 else z.transpose(2, 0, 1))


def closed_loops(sc: Scenario, mc: int, seed: int, *, compare: bool = True,
                 progress: ProgressFn | None = None) -> tuple[dict[str, Array], dict[str, Loop]]:
    """The fixed bank's loop (the paper's): the arrays of §6 and, by controller
    (:data:`CONTROLLERS`; the adaptive one alone without ``compare``), every closed loop's
    true trajectory and applied control on the same noise."""
    S, H, n, p_out = sc.steps, len(sc.hypotheses), sc.model.n, sc.model.p
    n_ctrl = len(CONTROLLERS) if compare else 1
    B = n_ctrl * mc
    F, i_des, i_nom = H + 2, H, H + 1  # filters: bank, desired (true J(t)), nominal (J0)
    fb, ta = reference_bank(sc), tick_arrays(sc)
    x_ref = command_reference(sc)
    noise = draw_noise(sc, seed, mc)

    # Tick-major histories, which are also the loop's state, runs on the last axis so that
    # every quantity of a tick is a contiguous row: xu[k] = [x(k); u(k)] of every closed loop
    # (runs: adaptive, then desired and nominal on the same noise), post[k + 1] = p(k) of the
    # adaptive runs, (H, mc).
    xu = np.empty((S + 1, n + 1, B))
    w, v = np.empty((S, n, B)), np.empty((S, p_out, B))
    for i in range(n_ctrl):
        runs = slice(i * mc, (i + 1) * mc)
        xu[0, :n, runs] = noise.x0.T
        w[..., runs] = noise.w.transpose(1, 2, 0)
        v[..., runs] = noise.v.transpose(1, 2, 0)
    post = np.empty((S + 1, H, mc))
    post[0] = 1.0 / H
    x_hat = np.empty((S, n, mc))
    u_des = np.empty((S, mc))
    fast = sc.floor > 0.0 and sc.switch_probability <= 0.0  # else the log-domain eq. (6)
    logp = partition.uniform_log_prior(H, (mc,))

    # Filter-major work buffers and fixed views of them
    r = np.zeros((F, bank_mod.step_inputs(n, p_out), B))  # [x̂(k−1); u(k−1); z(k); 1]
    r[:, -1] = 1.0
    r_x, r_u, r_z = r[:, :n], r[:, n], r[:, n + 1:n + 1 + p_out]
    o = np.empty((F, bank_mod.step_outputs(n, p_out), B))  # [x̂(k|k); ν(k); u_i(k)]
    xf, uf = o[:H, :n, :mc], o[:, n + p_out]
    nu = o[:H, n, :mc] if p_out == 1 else o[:H, n:n + p_out, :mc]
    u_bank = uf[:H, :mc]
    q, x_next = np.empty((H, mc)), np.empty((n, B))
    report_every = max(1, S // 100)
    Hm = bank_mod.measurement_matrix(sc)
    # one output that is one state (the paper's heading): z − v is that state itself
    measured = measured_state(Hm[0]) if p_out == 1 else None
    nonlinear = None if sc.model.truth is None else family.nonlinear_step(sc)
    theta_true = sc.true_theta()

    for k in range(S):
        u = xu[k, n]
        # z(k) = H x(k) + v(k) (eq. 2), to every filter
        if measured is not None:
            np.add(xu[k, measured], v[k, 0], out=r_z[:, 0])
        elif p_out == 1:
            np.add(Hm[0] @ xu[k, :n], v[k, 0], out=r_z[:, 0])
        else:
            np.add(Hm @ xu[k, :n], v[k], out=r_z)
        np.matmul(ta.step[k], r, out=o)
        if p_out == 1:
            np.square(nu, out=q)
            q *= ta.half_precision[k]  # q_i = ν_i² / (2 S_i) (eq. 7)
        else:  # q_i = ν_iᵀ (½ S_i⁻¹) ν_i
            np.einsum("hab,ham,hbm->hm", ta.half_precision[k], nu, nu, out=q)
        p = post[k + 1]
        if fast:
            partition.floored_update(post[k], q, ta.norm[k], sc.floor, out=p)
        else:
            logp = partition.posterior_update(logp, (ta.log_norm[k] - q).T, floor=sc.floor,
                                              switch_probability=sc.switch_probability)
            np.exp(logp.T, out=p)
        partition.fuse_control(p[:, None], xf, axis=0, out=x_hat[k])  # x̂ = Σ p_i x̂_i
        partition.fuse_control(p, u_bank, axis=0, out=u[:mc])  # eq. (5)
        if compare:
            u[mc : 2 * mc] = uf[i_des, mc : 2 * mc]
            u[2 * mc :] = uf[i_nom, 2 * mc :]
        if sc.u_max is not None:  # the applied control of every closed loop
            model.saturate(u, sc.u_max, out=u)
        u_des[k] = uf[i_des, :mc]
        r_x[...] = o[:, :n]
        r_u[...] = u
        if nonlinear is None:
            np.matmul(ta.plant[k], xu[k], out=x_next)
        else:
            x_next[...] = nonlinear(xu[k, :n].T, u, theta_true[k]).T
        np.add(x_next, w[k], out=xu[k + 1, :n])
        if progress is not None and (k % report_every == 0 or k == S - 1):
            progress(k + 1, S)

    x_all = xu[:, :n].transpose(2, 0, 1)  # (B, S + 1, n)
    u_all = xu[:S, n].T  # (B, S)
    arrays: dict[str, Array] = {
        "t": sc.t,
        "z": measurements_array(measurement(Hm, xu[:S, :n, :mc]) + v[..., :mc]),
        "u": np.ascontiguousarray(u_all[:mc]),
        "u_desired": model.saturate(np.ascontiguousarray(u_des.T), sc.u_max),
        "x_true": np.ascontiguousarray(x_all[:mc, :S]),
        "x_hat": np.ascontiguousarray(x_hat.transpose(2, 0, 1)),
        "posterior": np.ascontiguousarray(post[1:].transpose(2, 0, 1)),
        "J_true": sc.true_parameters()[0],
        "psi_cmd": x_ref[:, sc.model.reference_index].copy(),
        **outputs.model_arrays(sc, fb),
        **outputs.theta_arrays(sc),
    }
    loops = {name: (x_all[i * mc : (i + 1) * mc], u_all[i * mc : (i + 1) * mc])
             for i, name in enumerate(CONTROLLERS[:n_ctrl])}
    return arrays, loops


def lq_cost(sc: Scenario, x: Array, u: Array, x_ref: Array, start: int = 0) -> Array:
    """Realized eq. (4) cost of each run: Σ_k (eᵀ W_x e + w_u u²) + e(S)ᵀ W_f e(S), e = x − x_ref,
    the sum over the ticks k >= ``start`` (a window up to the end; 0: the whole run).

    ``x (M, S + 1, n)`` includes the terminal state; x_ref(S) = x_ref(S − 1). ``u (M, S)`` is
    the applied control, i.e. already saturated by the scenario's ``u_max``
    (:func:`pac.core.model.saturate`; the engine's ``u`` and the plant's record both are).
    W_x and W_f are the scenario's weights: scalars times I, or n × n matrices."""
    e = x - np.vstack([x_ref, x_ref[-1:]])
    running = _quadratic(sc.state_weight, e[:, start:-1], axis=(1, 2)) + (
        sc.control_weight * np.sum(u[:, start:] ** 2, axis=1))
    out: Array = running + _quadratic(sc.terminal_weight, e[:, -1], axis=1)
    return out


def _quadratic(w: scenario.Weight, e: Array, axis: int | tuple[int, ...]) -> Array:
    """Σ eᵀ W e over ``axis`` (the states' axis last): w Σ e² for a scalar weight w."""
    if isinstance(w, tuple):
        quad: Array = np.einsum("...i,ij,...j->...", e, np.array(w), e)  # (M, S) or (M,)
        return quad.sum(axis=1) if quad.ndim == 2 else quad
    out: Array = w * np.sum(e**2, axis=axis)
    return out


def desired_control(sc: Scenario, z: Array, u: Array) -> Array:
    """The desired control (the LQG of a filter that knows J(t)) on given measurements and
    applied controls, ``z (M, S)`` (``(M, S, p)`` for p outputs), ``u (M, S)`` → ``(M, S)``:
    what the engine computes inline, for a
    trajectory recorded elsewhere (a distributed run). Same offline map, same arithmetic,
    and, like the engine's, saturated by the scenario's ``u_max``: what the desired
    controller would apply."""
    H, n, p = len(sc.hypotheses), sc.model.n, sc.model.p
    M_des = step_maps(sc)[:, H]  # (S, n + p + 2, n + p + 1): the desired filter's affine tick
    u = np.atleast_2d(u)
    z = np.asarray(z, dtype=float).reshape(u.shape[0], u.shape[1], p)
    r = np.zeros((z.shape[0], bank_mod.step_inputs(n, p)))
    r[:, -1] = 1.0
    out = np.empty(u.shape)
    for k in range(z.shape[1]):
        r[:, n + 1:n + 1 + p] = z[:, k]
        o = r @ M_des[k]
        out[:, k] = model.saturate(o[:, n + p], sc.u_max)
        r[:, :n] = o[:, :n]
        r[:, n] = u[:, k]
    return out
