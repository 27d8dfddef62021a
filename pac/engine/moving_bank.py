"""The in-process engine with a bank that moves (docs/moving-bank.md), vectorized over runs.

Every Monte Carlo run has its own N slots (the scenario's bank size); slot n of run m runs the
filter of a θ (the paper's (J, C), or any model's parameters) that the rule
(:mod:`pac.core.moving`) may replace while the loop runs. The offline quantities of every θ
ever used — its affine tick map (:func:`pac.core.bank.affine_step_maps` of
:func:`pac.core.bank.build` for that θ alone), 1/(2S) and the eq. (7) normalization — are
computed once per θ into a :class:`ThetaLibrary` and shared by every run that uses it. A
tick of the whole experiment:

* plant (the linear model, or the ``[plant] truth`` ODE) and measurement as in
  :mod:`pac.engine.loops`;
* every slot's filter step gathered from the library: one matmul over (N, M);
* eq. (7) likelihoods, eq. (6) with the floor (the fixed engine's partition functions),
  x̂ = Σ p_i x̂_i and the fused control u (eq. 5);
* the leaders' streaks of all runs at once (:func:`pac.core.moving.update_streak`) and
  :func:`pac.core.moving.decide` for the runs whose streak reached the dwell only.

A move decided at k takes effect at k + 1 (docs/moving-bank.md, "Conventions"): the newcomer
takes the retired slot's index, its filter starts from the fused x̂(k|k) with its own offline
sequences (P_θ(k|k) included: the library's map at k + 1 predicts from it), and before
Bayes the posterior is :func:`pac.core.partition.enter_at_floor` at that index. The known-J
filter (u_desired) runs beside on the same measurements, as in the fixed engine.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pac.core import Array, family, kalman, model, moving, partition
from pac.core import bank as bank_mod
from pac.core.scenario import Scenario
from pac.engine import loops as fixed
from pac.engine import outputs
from pac.engine.result import Simulation
from pac.engine.summary import summarize


@dataclass
class ThetaLibrary:
    """The offline sequences of every θ a run has used, tick-major, indexed by θ number:
    ``step[k, θ]`` the (n + p + 1, n + p + 2) affine tick on column vectors,
    ``half_precision[k, θ]`` = 1 / (2 S_θ(k)) for one output, the (p, p) ½ S_θ(k)⁻¹ for p,
    ``norm[k, θ]`` = det(2π S_θ(k))^(−½), ``log_norm`` its log (eq. 7); ``thetas`` the θ of
    each number."""

    sc: Scenario
    x_ref: Array
    step: Array = field(init=False)
    half_precision: Array = field(init=False)
    norm: Array = field(init=False)
    log_norm: Array = field(init=False)
    thetas: list[tuple[float, ...]] = field(default_factory=list)
    index: dict[tuple[float, ...], int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        S, n, p = self.sc.steps, self.sc.model.n, self.sc.model.p
        self.step = np.empty((S, 0, bank_mod.step_outputs(n, p), bank_mod.step_inputs(n, p)))
        self.norm = self.log_norm = np.empty((S, 0))
        self.half_precision = np.empty((S, 0) if p == 1 else (S, 0, p, p))

    def __len__(self) -> int:
        return len(self.thetas)

    def ensure(self, thetas: list[tuple[float, ...]]) -> list[int]:
        """The library's numbers of ``thetas``, computing (once, together) those it lacks."""
        new = list(dict.fromkeys(t for t in thetas if t not in self.index))
        if new:
            S = self.sc.steps
            theta = np.repeat(np.array(new, dtype=float)[:, None, :], S, axis=1)
            fb = bank_mod.build(self.sc, theta)
            M = bank_mod.affine_step_maps(fb, self.x_ref,
                                          np.asarray(self.sc.x0_hat, dtype=float),
                                          bank_mod.measurement_matrix(self.sc))
            half = (0.5 / fb.S[..., 0, 0].T if self.sc.model.p == 1 else
                    kalman.half_precision(np.ascontiguousarray(np.swapaxes(fb.S, 0, 1))))
            self.add(new, np.swapaxes(M, -1, -2), half, fb.loglik_offset.T)
        return [self.index[t] for t in thetas]

    def add(self, thetas: list[tuple[float, ...]], step: Array, half_precision: Array,
            log_norm: Array) -> list[int]:
        """Add sequences computed elsewhere: ``step (S, F, n + p + 1, n + p + 2)``,
        ``half_precision`` as the library holds it, ``log_norm (S, F)``."""
        self.step = np.concatenate([self.step, step], axis=1)
        self.half_precision = np.concatenate([self.half_precision, half_precision], axis=1)
        self.log_norm = np.concatenate([self.log_norm, log_norm], axis=1)
        self.norm = np.concatenate([self.norm, np.exp(log_norm)], axis=1)
        for t in thetas:
            self.index[t] = len(self.thetas)
            self.thetas.append(t)
        return [self.index[t] for t in thetas]


@dataclass(frozen=True)
class MovingRun:
    """The moving bank's loop: the arrays of §6 plus the slots' θ (``bank_J``, ``bank_C`` for
    the paper's, ``bank_theta (M, S, N, P)`` for another model), the moves and the true
    trajectory x (M, S + 1, n) and applied control u (M, S)."""

    arrays: dict[str, Array]
    moves: list[dict[str, Any]]
    x: Array
    u: Array


def run_loop(sc: Scenario, mc: int, seed: int, progress: fixed.ProgressFn | None = None
             ) -> MovingRun:
    """Monte Carlo runs of the moving bank's closed loop (module docstring)."""
    S, N, rule, n, p_out = sc.steps, len(sc.hypotheses), sc.bank, sc.model.n, sc.model.p
    dwell = rule.dwell_ticks(sc.dt)
    paper = sc.theta_is_J_C  # the summary's and figures' bank_J
    Hm = bank_mod.measurement_matrix(sc)  # (p, n)
    # one output that is one state (the paper's heading): z − v is that state itself
    measured = fixed.measured_state(Hm[0]) if p_out == 1 else None
    nonlinear = None if sc.model.truth is None else family.nonlinear_step(sc)
    theta_true = sc.true_theta()
    x_ref = fixed.command_reference(sc)
    ta = fixed.tick_arrays(sc)
    des = ta.step[:, N]  # (S, n + p + 1, n + p + 2): the reference bank's known-J filter
    noise = fixed.draw_noise(sc, seed, mc)
    lib = ThetaLibrary(sc, x_ref)
    # the initial bank's sequences are the fixed engine's (its reference bank's first N rows)
    half = ta.half_precision[:, :, 0] if p_out == 1 else ta.half_precision
    first = lib.add([tuple(h.theta) for h in sc.hypotheses], ta.step[:, :N], half,
                    ta.log_norm[:, :, 0])
    theta = np.repeat(np.array(first, dtype=np.int64)[:, None], mc, axis=1)  # (N, M)
    bank = [moving.BankState.initial(sc.hypotheses)] * mc  # per run (its slots and added)
    leader = np.full(mc, -1, dtype=np.int64)
    streak = np.zeros(mc, dtype=np.int64)

    x = np.empty((S + 1, n, mc))
    x[0] = noise.x0.T
    w, v = noise.w.transpose(1, 2, 0), noise.v.transpose(1, 2, 0)  # (S, n, M), (S, p, M)
    u = np.zeros((S, mc))
    post = np.empty((S + 1, N, mc))  # post[k + 1] = p(k), slot-major
    post[0] = 1.0 / N
    x_hat = np.empty((S, n, mc))
    u_des = np.empty((S, mc))
    bank_theta = np.empty((S, N, mc), dtype=np.int64)
    fast = sc.floor > 0.0 and sc.switch_probability <= 0.0  # else the log-domain eq. (6)
    logp = partition.uniform_log_prior(N, (mc,))

    r = np.zeros((N, mc, bank_mod.step_inputs(n, p_out)))  # [x̂(k−1); u(k−1); z(k); 1]
    r[:, :, -1] = 1.0
    r_des = np.zeros((bank_mod.step_inputs(n, p_out), mc))
    r_des[-1] = 1.0
    zs, i_u = slice(n + 1, n + 1 + p_out), n + p_out  # z(k) in r; u_i(k) in o
    q = np.empty((N, mc))
    pending: list[tuple[int, int, int]] = []  # (run, slot, θ) of the moves decided at k − 1
    moves: list[dict[str, Any]] = []
    report_every = max(1, S // 100)

    for k in range(S):
        prior = post[k]
        if pending:  # the moves of k − 1 take effect: hand-off and entry at the floor
            prior = prior.copy()
            for m, slot, th in pending:
                theta[slot, m] = th
                r[slot, m, :n] = x_hat[k - 1, :, m]  # the fused x̂(k−1|k−1)
                with np.errstate(divide="ignore"):
                    entered = partition.enter_at_floor(np.log(prior[:, m]), slot, sc.floor)
                prior[:, m] = np.exp(entered)
                if not fast:
                    logp[m] = entered
            pending = []
        bank_theta[k] = theta
        if measured is not None:  # z(k) (eq. 2), (p, M)
            z = x[k, measured][None] + v[k]
        elif p_out == 1:
            z = (Hm[0] @ x[k])[None] + v[k]
        else:
            z = Hm @ x[k] + v[k]
        r[:, :, zs] = z.T
        r_des[zs] = z
        o = np.einsum("nmij,nmj->nmi", lib.step[k][theta], r)  # (N, M, n + p + 1): [x̂; ν; u_i]
        o_des = des[k] @ r_des
        if p_out == 1:
            np.square(o[..., n], out=q)
            q *= lib.half_precision[k][theta]  # q_i = ν_i² / (2 S_i) (eq. 7)
        else:  # q_i = ν_iᵀ (½ S_i⁻¹) ν_i
            nu = o[..., n:n + p_out]
            np.einsum("nmab,nma,nmb->nm", lib.half_precision[k][theta], nu, nu, out=q)
        p = post[k + 1]
        if fast:
            partition.floored_update(prior, q, lib.norm[k][theta], sc.floor, out=p)
        else:
            logp = partition.posterior_update(logp, (lib.log_norm[k][theta] - q).T,
                                              floor=sc.floor,
                                              switch_probability=sc.switch_probability)
            np.exp(logp.T, out=p)
        partition.fuse_control(p[:, None], np.moveaxis(o[..., :n], -1, 1), axis=0,
                               out=x_hat[k])  # x̂ = Σ p_i x̂_i
        partition.fuse_control(p, o[..., i_u], axis=0, out=u[k])  # eq. (5)
        if sc.u_max is not None:
            model.saturate(u[k], sc.u_max, out=u[k])
        u_des[k] = o_des[i_u]
        r[:, :, :n] = o[..., :n]
        r[:, :, n] = u[k]
        r_des[:n] = o_des[:n]
        r_des[n] = u[k]
        if nonlinear is None:
            x[k + 1] = ta.plant[k] @ np.vstack([x[k], u[k]]) + w[k]  # eq. (3)
        else:
            x[k + 1] = nonlinear(x[k].T, u[k], theta_true[k]).T + w[k]
        if rule.moving:  # moving.decide, its streaks batched over the runs
            leader, streak = moving.update_streak(p.T, leader, streak, rule.threshold)
            for m in np.flatnonzero(streak >= dwell).tolist():
                streak[m] = 0  # the streak restarts after every decision
                bank[m], move = moving.at_dwell(bank[m], int(leader[m]), k, p[:, m].tolist(),
                                                rule)
                if move is None:
                    continue
                (th,) = lib.ensure([move.added.theta])
                pending.append((m, move.index, th))
                moves.append(_move_entry(m, move, sc, paper))
        if progress is not None and (k % report_every == 0 or k == S - 1):
            progress(k + 1, S)

    thetas = np.asarray(lib.thetas)[bank_theta.transpose(2, 0, 1)]  # (M, S, N, P)
    slot_theta = ({"bank_J": thetas[..., 0], "bank_C": thetas[..., 1]} if paper
                  else {"bank_theta": thetas})
    arrays: dict[str, Array] = {
        "t": sc.t,
        "z": fixed.measurements_array(fixed.measurement(Hm, x[:S]) + v),
        "u": np.ascontiguousarray(u.T),
        "u_desired": model.saturate(np.ascontiguousarray(u_des.T), sc.u_max),
        "x_true": np.ascontiguousarray(x[:S].transpose(2, 0, 1)),
        "x_hat": np.ascontiguousarray(x_hat.transpose(2, 0, 1)),
        "posterior": np.ascontiguousarray(post[1:].transpose(2, 0, 1)),
        **slot_theta,
        "J_true": sc.true_parameters()[0],
        "psi_cmd": x_ref[:, sc.model.reference_index].copy(),
        **outputs.model_arrays(sc, fixed.reference_bank(sc)),
        **outputs.theta_arrays(sc),
    }
    return MovingRun(arrays, moves, np.ascontiguousarray(x.transpose(2, 0, 1)),
                     np.ascontiguousarray(u.T))


def _move_entry(run: int, move: moving.Move, sc: Scenario, paper: bool) -> dict[str, Any]:
    """A move as ``summary["bank"]["moves"]`` lists it (docs/moving-bank.md; another model's
    slots name θ by parameter: :meth:`pac.core.moving.Slot.entry`)."""
    names = None if paper else sc.model.parameters
    return {"run": run, "k": move.k, "t_s": round(move.k * sc.dt, 10), "kind": move.kind,
            "index": move.index, "added": move.added.entry(names),
            "retired": move.retired.entry(names)}


def simulate(sc: Scenario, mc: int, seed: int, *, compare: bool = True,
             progress: fixed.ProgressFn | None = None) -> Simulation:
    """:func:`pac.engine.simulate.simulate` of a scenario whose bank moves. With ``compare``
    the known_J and nominal_J0 loops and the fixed bank's (the same scenario with
    ``bank.moving`` false) run on the same noise (noise is drawn per run from [seed, m])."""
    started = time.perf_counter()
    run = run_loop(sc, mc, seed, progress)
    x_ref = fixed.command_reference(sc)
    loops: dict[str, fixed.Loop] = {"adaptive": (run.x, run.u)}
    if compare:
        fixed_sc = replace(sc, bank=replace(sc.bank, moving=False))
        _, others = fixed.closed_loops(fixed_sc, mc, seed, compare=True)
        loops |= {"known_J": others["known_J"], "nominal_J0": others["nominal_J0"],
                  "fixed_bank": others["adaptive"]}
    costs = {name: fixed.lq_cost(sc, *loop, x_ref) for name, loop in loops.items()}
    ident = outputs.moving_identification(sc.t, run.arrays["posterior"],
                                          *outputs.slot_parameters(sc, run.arrays))
    bank: dict[str, Any] = {"moving": True, "tolerance": outputs.WITHIN,
                            "moves_total": len(run.moves), "moves": run.moves,
                            "identification": ident}
    k_id = identified_tick(sc, ident)
    if compare:
        t_from = None if k_id is None else round(float(sc.t[k_id]), 10)
        window: dict[str, Any] = {"t_from_s": t_from}
        if k_id is not None:
            windowed = {name: fixed.lq_cost(sc, *loop, x_ref, start=k_id)
                        for name, loop in loops.items()}
            window |= {name: {"mean": float(np.mean(c)), "std": float(np.std(c))}
                       for name, c in windowed.items()}
            for name in ("adaptive", "fixed_bank", "nominal_J0"):
                window[f"{name}_over_known_J"] = float(
                    np.mean(windowed[name]) / np.mean(windowed["known_J"]))
        bank["cost_after_identification"] = window
    wall = time.perf_counter() - started
    return Simulation(run.arrays, summarize(sc, run.arrays, engine="inprocess", mc=mc,
                                             seed=seed, wall_s=wall, costs=costs,
                                             extra={"bank": bank}))


def identified_tick(sc: Scenario, identification: list[dict[str, Any]]) -> int | None:
    """The tick from which the last stretch of constant truth is identified (its
    ``time_to_p90_s``: the mean posterior mass within :data:`pac.engine.outputs.WITHIN` of
    the true J reaches 0.9); None if it never is. The windowed costs start there."""
    last = identification[-1] if identification else None
    if last is None or last["time_to_p90_s"] is None:
        return None
    return sc.tick_of(last["t_start_s"] + last["time_to_p90_s"])


