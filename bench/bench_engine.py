"""Benchmark of the in-process engine (``pac.engine.simulate.simulate``).

    .venv/bin/python bench/bench_engine.py                 # full run (~4 min), writes the docs
    .venv/bin/python bench/bench_engine.py --quick         # smoke test (seconds), to a tmp dir
    .venv/bin/python bench/bench_engine.py --out-dir DIR   # DIR/benchmarks.md, DIR/figures/

Measured in one process (except the scaling grid, where every configuration runs in a fresh
subprocess so that its peak memory is its own):

1. Simulation I (sim1, 600 ticks, 100 runs): cold first call (offline bank not cached yet) and
   best-of-N warm wall time, with ``compare=False`` (the PAC loop alone) and ``compare=True``
   (three closed loops: adaptive, known-J, nominal); sim1 and sim2 against the engine of an
   earlier commit (``--baseline REV``, default ``baseline.DEFAULT_REV``: the engine before the
   per-tick precomputation), checked out in a temporary worktree, each engine in fresh
   interpreters of its own (``bench/side.py engine``) alternating, after checking they agree.
2. A baseline written here in the style of filterpy: one ``KalmanFilter`` object per hypothesis
   (plus the known-J and nominal reference filters the engine also runs), each computing its
   covariance online every step, a plain-python log-domain posterior with the floor, stepped one
   run at a time. It is checked to reproduce the engine's trajectories before it is timed.
3. Scaling over runs x hypotheses (grid J0·linspace(1, 4, H)): wall time and peak memory.
4. The moving bank (sim3 × 100 against sim2 × 100, printed; ``--moving`` runs it alone).
5. The figure ``figures/engine_scaling.png`` and the section "## In-process engine" of
   ``benchmarks.md`` in docs/ (other sections of that file are left untouched); the section's
   text is ``bench/templates/engine.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import math
import pstats
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import report
from baseline import DEFAULT_REV, checkout, describe, side  # bench/ is on sys.path

import pac.engine.summary  # noqa: F401  (imported by simulate() on first call; keep it out of "cold")
from pac.core import bank as bank_mod
from pac.core import model
from pac.core.scenario import Hypothesis, Scenario
from pac.core.scenario import load as load_scenario
from pac.engine import loops
from pac.engine import simulate as sim_mod
from pac.engine.result import Simulation

TARGET_SIM1_S = 0.030
TARGET_SPEEDUP = 100.0
TARGET_BIG_S = 3.0
TARGET_BIG_BYTES = 2 * 1024**3
MACHINE = ("nproc", "cpu", "python", "numpy", "blas", "OPENBLAS_CORETYPE",
           "OPENBLAS_NUM_THREADS", "platform")


@dataclasses.dataclass(frozen=True)
class Config:
    duration: float  # seconds of sim1 (60 s = 600 ticks)
    mc: int  # Monte Carlo runs of the sim1 case
    engine_repeats: int
    baseline_runs: int  # runs the baseline is timed on (scaled linearly to mc)
    baseline_repeats: int
    scale_runs: tuple[int, ...]
    scale_hyps: tuple[int, ...]
    scale_repeats: int
    scale_passes: int  # passes over the grid, each configuration in a fresh subprocess


FULL = Config(60.0, 100, 30, 10, 5, (100, 1000), (4, 16, 64), 5, 2)
QUICK = Config(5.0, 10, 3, 2, 1, (10, 40), (4, 8), 2, 1)


# --------------------------------------------------------------------------- helpers


def call_times(fn: Callable[[], Any], n: int,
               clock: Callable[[], float] = time.perf_counter) -> list[float]:
    """The time of each of n calls (``clock=time.process_time``: the process's CPU time, all
    threads, which other processes competing for the cores disturb less than wall time)."""
    times = []
    for _ in range(n):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return times


def maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def with_duration(sc: Scenario, duration: float) -> Scenario:
    return sc if math.isclose(sc.duration, duration) else sc.with_duration(duration)


def hypothesis_grid(sc: Scenario, n: int) -> Scenario:
    """The scenario with n hypotheses J0·linspace(1, 4, n) (same damping C)."""
    hyps = tuple(
        Hypothesis(f"j{i + 1}", float(sc.J_nominal * f), sc.C)
        for i, f in enumerate(np.linspace(1.0, 4.0, n))
    )
    return dataclasses.replace(sc, hypotheses=hyps)


def clear_engine_cache() -> None:
    loops.reference_bank.cache_clear()
    loops.step_maps.cache_clear()
    loops.tick_arrays.cache_clear()


# --------------------------------------------------------------------------- 1. sim1


@dataclasses.dataclass(frozen=True)
class Sim1:
    """Seconds of the sim1 calls of table 1."""

    offline_s: float  # offline bank + step maps, once per scenario
    cold_s: float  # the first call, offline bank included
    warm: list[float]  # compare=False, each call
    compare: list[float]  # compare=True, each call
    warm_cpu: float  # best process CPU time, compare=False
    compare_cpu: float
    noise_s: float  # best draw_noise(mc)

    @property
    def warm_s(self) -> float:
        return min(self.warm)

    @property
    def warm_median(self) -> float:
        return float(np.median(self.warm))


def measure_sim1(sc: Scenario, mc: int, n: int) -> tuple[Sim1, Simulation]:
    """Table 1, and the cold call's output (the baseline's reference)."""
    clear_engine_cache()
    t0 = time.perf_counter()
    loops.tick_arrays(sc)
    offline_s = time.perf_counter() - t0
    clear_engine_cache()
    t0 = time.perf_counter()
    eng = sim_mod.simulate(sc, mc=mc, seed=0, compare=False)
    cold_s = time.perf_counter() - t0

    def adaptive() -> None:
        sim_mod.simulate(sc, mc=mc, seed=0, compare=False)

    def three_loops() -> None:
        sim_mod.simulate(sc, mc=mc, seed=0, compare=True)

    out = Sim1(offline_s=offline_s, cold_s=cold_s, warm=call_times(adaptive, n),
               compare=call_times(three_loops, n),
               warm_cpu=min(call_times(adaptive, n, time.process_time)),
               compare_cpu=min(call_times(three_loops, n, time.process_time)),
               noise_s=min(call_times(lambda: loops.draw_noise(sc, 0, mc), n)))
    eng_cmp = sim_mod.simulate(sc, mc=mc, seed=0, compare=True)
    assert np.array_equal(eng_cmp["u"], eng["u"]), "compare=True changed the adaptive loop"
    return out, eng


@dataclasses.dataclass(frozen=True)
class Previous:
    """This engine against the engine of the baseline commit on one case."""

    case: str
    compare: bool
    new: float  # best seconds
    old: float
    diff: float  # largest absolute difference of the output arrays


PREVIOUS_PASSES = 2


def against_previous(tree: Path, case: str, duration: float, mc: int, compare: bool, n: int
                     ) -> Previous:
    """Best wall time of n calls of this tree's engine and of the baseline tree's, each in
    fresh interpreters (``bench/side.py engine``), PREVIOUS_PASSES passes of each alternating
    so that both see the same load; and the largest absolute difference of their output
    arrays."""
    args = [case, repr(duration), str(mc), str(compare), str(max(1, n // PREVIOUS_PASSES))]
    t_new, t_old = math.inf, math.inf
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as tmp:
        new_npz, old_npz = f"{tmp}/new.npz", f"{tmp}/old.npz"
        for _ in range(PREVIOUS_PASSES):
            t_old = min(t_old, *side(tree, "engine", *args, old_npz))
            t_new = min(t_new, *side(report.ROOT, "engine", *args, new_npz))
        with np.load(new_npz) as new, np.load(old_npz) as old:
            diff = max(float(np.max(np.abs(new[k] - old[k]))) for k in new.files)
    return Previous(case=case, compare=compare, new=t_new, old=t_old, diff=diff)


# --------------------------------------------------------------------------- 2. baseline


class KalmanFilter:
    """A filterpy-style linear Kalman filter (cf. filterpy/kalman/kalman_filter.py): column
    vectors, matrices as attributes, covariance propagated online at every step.

    It is leaner than filterpy's (no x_prior/x_post copies, the log-likelihood is computed
    directly from y and S rather than lazily through scipy's logpdf), so the baseline is, if
    anything, faster than the library it imitates."""

    def __init__(self, dim_x: int, dim_z: int, dim_u: int) -> None:
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.B = np.zeros((dim_x, dim_u))
        self.Q = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self._I = np.eye(dim_x)
        self.y = np.zeros((dim_z, 1))
        self.S = np.zeros((dim_z, dim_z))
        self.K = np.zeros((dim_x, dim_z))
        self.log_likelihood = 0.0

    def predict(self, u: np.ndarray) -> None:
        self.x = self.F @ self.x + self.B @ u
        self.P = self.F @ self.P @ self.F.T + self.Q

    def update(self, z: np.ndarray) -> None:
        self.y = z - self.H @ self.x
        PHT = self.P @ self.H.T
        self.S = self.H @ PHT + self.R
        SI = np.linalg.inv(self.S)
        self.K = PHT @ SI
        self.x = self.x + self.K @ self.y
        I_KH = self._I - self.K @ self.H
        self.P = I_KH @ self.P @ I_KH.T + self.K @ self.R @ self.K.T
        # scalar measurement: ln N(y; 0, S)
        s, y = float(self.S[0, 0]), float(self.y[0, 0])
        self.log_likelihood = -0.5 * (math.log(2.0 * math.pi * s) + y * y * float(SI[0, 0]))


@dataclasses.dataclass
class BaselineModels:
    """Offline per-filter models and LQ gains: the H hypotheses, then known-J, then nominal."""

    Phi: list[np.ndarray]  # (S, 3, 3) per filter
    G: list[np.ndarray]  # (S, 3, 1) per filter
    L: list[np.ndarray]  # (S, 3) per filter
    time_varying: list[bool]


def baseline_models(sc: Scenario) -> BaselineModels:
    S = sc.steps
    J_true, C_true = sc.true_parameters()
    Js = [np.full(S, h.J) for h in sc.hypotheses] + [J_true, np.full(S, sc.J_nominal)]
    Cs = [np.full(S, h.C) for h in sc.hypotheses] + [C_true, np.full(S, sc.C)]
    Phi, G = model.discrete_model(np.array(Js), np.array(Cs), sc.T, sc.gain, sc.dt)
    L = bank_mod.lq_gains(sc, Phi, G)  # offline LQ gains (pac.core.lqg), as the brief allows
    tv = [bool(np.ptp(J) > 0 or np.ptp(C) > 0) for J, C in zip(Js, Cs, strict=True)]
    return BaselineModels(
        Phi=list(Phi), G=[g[..., None] for g in G], L=list(L), time_varying=tv
    )


def baseline(sc: Scenario, mdl: BaselineModels, seed: int, runs: range) -> dict[str, np.ndarray]:
    """Partitioned adaptive control, one run at a time, one filter object at a time."""
    if sc.switch_probability > 0.0:
        raise NotImplementedError("baseline: Markov switching prior not implemented")
    S, H = sc.steps, len(sc.hypotheses)
    F = H + 2
    i_des = H
    Hm = model.MEASUREMENT_MATRIX
    Qd = bank_mod.noise_covariance(sc)
    R = np.array([[sc.R]])
    P0 = np.array(sc.P0)
    x0_hat = np.asarray(sc.x0_hat, dtype=float)[:, None]
    x_ref = loops.command_reference(sc)
    Phi_true, G_true = mdl.Phi[i_des], mdl.G[i_des][..., 0]
    floor = sc.floor
    n_runs = len(runs)
    out = {
        "u": np.empty((n_runs, S)),
        "u_desired": np.empty((n_runs, S)),
        "posterior": np.empty((n_runs, S, H)),
        "x_hat": np.empty((n_runs, S, 3)),
        "x_true": np.empty((n_runs, S, 3)),
    }
    for r, m in enumerate(runs):
        noise = loops.draw_noise(sc, seed, range(m, m + 1))
        w, v = noise.w[0], noise.v[0]
        filters = []
        for i in range(F):
            kf = KalmanFilter(3, 1, 1)
            kf.x, kf.P = x0_hat.copy(), P0.copy()
            kf.F, kf.B = mdl.Phi[i][0], mdl.G[i][0]
            kf.Q, kf.H, kf.R = Qd, Hm, R
            filters.append(kf)
        logp = [-math.log(H)] * H
        x = noise.x0[0].copy()
        u_prev = np.zeros((1, 1))
        lls, us = [0.0] * F, [0.0] * F
        for k in range(S):
            z = np.array([[x[0] + v[k]]])
            for i, kf in enumerate(filters):
                if k > 0:
                    if mdl.time_varying[i]:
                        kf.F, kf.B = mdl.Phi[i][k - 1], mdl.G[i][k - 1]
                    kf.predict(u_prev)
                kf.update(z)
                lls[i] = kf.log_likelihood
                us[i] = -float(mdl.L[i][k] @ (kf.x[:, 0] - x_ref[k]))
            # eq. (6) in the log domain, then the floor
            a = [logp[i] + lls[i] for i in range(H)]
            peak = max(a)
            lse = peak + math.log(sum(math.exp(ai - peak) for ai in a))
            p = [math.exp(ai - lse) for ai in a]
            if floor > 0.0:
                p = [max(pi, floor) for pi in p]
                tot = sum(p)
                p = [pi / tot for pi in p]
            logp = [math.log(pi) for pi in p]
            u = sum(p[i] * us[i] for i in range(H))  # eq. (5)
            x_hat = sum(p[i] * filters[i].x[:, 0] for i in range(H))
            out["u"][r, k] = u
            out["u_desired"][r, k] = us[i_des]
            out["posterior"][r, k] = p
            out["x_hat"][r, k] = x_hat
            out["x_true"][r, k] = x
            u_prev = np.array([[u]])
            x = Phi_true[k] @ x + G_true[k] * u + w[k]
    return out


def check_baseline(eng: Simulation, base: dict[str, np.ndarray], runs: range) -> float:
    """Assert the baseline reproduces the engine; returns the largest relative deviation of u."""
    worst = 0.0
    for key, ref_all in (
        ("u", eng["u"]),
        ("u_desired", eng["u_desired"]),
        ("posterior", eng["posterior"]),
        ("x_hat", eng["x_hat"]),
        ("x_true", eng["x_true"]),
    ):
        ref = ref_all[runs.start : runs.stop]
        scale = float(np.max(np.abs(ref)))
        np.testing.assert_allclose(base[key], ref, rtol=1e-9, atol=1e-9 * scale, err_msg=key)
        if key == "u":
            worst = float(np.max(np.abs(base[key] - ref)) / scale)
    return worst


@dataclasses.dataclass(frozen=True)
class Baseline:
    """The per-object baseline, timed on ``runs`` runs."""

    runs: int
    times: list[float]  # seconds of each repeat
    deviation: float  # largest |Δu| / max|u| against the engine
    filters: int  # filter objects: the H hypotheses, known-J and nominal
    ticks: int

    @property
    def best(self) -> float:
        return min(self.times)

    @property
    def median(self) -> float:
        return float(np.median(self.times))


def measure_baseline(sc: Scenario, eng: Simulation, runs: int, repeats: int) -> Baseline:
    """Checks the baseline against the engine's output on runs 0..runs-1, then times it."""
    mdl = baseline_models(sc)
    b_runs = range(runs)
    dev = check_baseline(eng, baseline(sc, mdl, 0, b_runs), b_runs)
    times = call_times(lambda: baseline(sc, mdl, 0, b_runs), repeats)
    return Baseline(runs=runs, times=times, deviation=dev, filters=len(sc.hypotheses) + 2,
                    ticks=sc.steps)


def speedups(s: Sim1, b: Baseline, mc: int) -> dict[str, float]:
    """The baseline scaled to mc runs against the engine: best / best, median / median, and
    the best baseline against the cold engine."""
    best, median = b.best / b.runs * mc, b.median / b.runs * mc
    return {"best": report.ratio(best, s.warm_s), "median": report.ratio(median, s.warm_median),
            "cold": report.ratio(best, s.cold_s)}


# --------------------------------------------------------------------------- 3. scaling


@dataclasses.dataclass(frozen=True)
class Point:
    """One configuration of the scaling grid, measured in its own subprocess."""

    runs: int
    hyps: int
    ticks: int
    cold_s: float
    warm_s: float
    cpu_s: float
    rss_base: int  # ru_maxrss after the imports [bytes]
    rss_peak: int  # ru_maxrss after the timed calls
    tracemalloc_peak: int


def run_one(runs: int, hyps: int, duration: float, repeats: int) -> Point:
    """Executed in a fresh subprocess (``--one``): time and memory of one configuration."""
    rss_base = maxrss_bytes()  # interpreter + numpy + scipy + pac imported, nothing run
    sc = hypothesis_grid(with_duration(load_scenario("sim1"), duration), hyps)

    def call() -> None:
        sim_mod.simulate(sc, mc=runs, seed=0, compare=False)

    t0 = time.perf_counter()
    call()
    cold = time.perf_counter() - t0
    warm = min(call_times(call, repeats))
    cpu = min(call_times(call, repeats, time.process_time))
    rss_peak = maxrss_bytes()
    tracemalloc.start()
    call()
    _, tm_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return Point(runs=runs, hyps=hyps, ticks=sc.steps, cold_s=cold, warm_s=warm, cpu_s=cpu,
                 rss_base=rss_base, rss_peak=rss_peak, tracemalloc_peak=tm_peak)


def run_subprocess(runs: int, hyps: int, cfg: Config) -> Point:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(runs), str(hyps),
           "--duration", str(cfg.duration), "--repeats", str(cfg.scale_repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr}")
    return Point(**json.loads(res.stdout.strip().splitlines()[-1]))


def best_of_passes(ps: list[Point]) -> Point:
    """Times: the best over the passes; memory: the largest (the baseline RSS: the least)."""
    return dataclasses.replace(
        ps[0], cold_s=min(p.cold_s for p in ps), warm_s=min(p.warm_s for p in ps),
        cpu_s=min(p.cpu_s for p in ps), rss_base=min(p.rss_base for p in ps),
        rss_peak=max(p.rss_peak for p in ps),
        tracemalloc_peak=max(p.tracemalloc_peak for p in ps))


def fit_cost(points: list[Point]) -> tuple[float, float, float]:
    """Least squares on the warm times, in relative error (each row weighted by 1/time, so
    the small configurations count as much as the large ones):

        time ≈ a + c·runs + b·runs·hyps

    a: per-tick call overhead × ticks; c: per-run work (noise drawing, plant, outputs);
    b: per run·hypothesis work (filter step, likelihood, posterior, fusion)."""
    R = np.array([p.runs for p in points], dtype=float)
    RH = np.array([p.runs * p.hyps for p in points], dtype=float)
    y = np.array([p.warm_s for p in points])
    A = np.stack([np.ones_like(R), R, RH], axis=1) / y[:, None]
    (a, c, b), *_ = np.linalg.lstsq(A, np.ones_like(y), rcond=None)
    return float(a), float(c), float(b)


def fit_eval(fit: tuple[float, float, float], runs: float, hyps: Any) -> Any:
    a, c, b = fit
    return a + c * runs + b * runs * hyps


# --------------------------------------------------------------------------- profile


@dataclasses.dataclass(frozen=True)
class Profile:
    total_s: float  # one warm call under cProfile
    rows: list[dict[str, Any]]  # func, ncalls, tottime, cumtime: the top entries by own time
    kernel_s: float  # the batched step products alone


def profile_sim1(sc: Scenario, mc: int, repeats: int, top: int = 10) -> Profile:
    """cProfile of one warm ``simulate(sc, mc, compare=False)``; top entries by own time. And
    the engine's central kernel alone: ``M[k] @ r`` for every tick, shapes as in simulate."""
    prof = cProfile.Profile()
    prof.enable()
    sim_mod.simulate(sc, mc=mc, seed=0, compare=False)
    prof.disable()
    st = pstats.Stats(prof)
    total = st.total_tt  # type: ignore[attr-defined]
    rows = []
    for (file, line, name), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        where = f"{Path(file).name}:{line}({name})" if line else name
        rows.append({"func": where, "ncalls": nc, "tottime": tt, "cumtime": ct})
    rows.sort(key=lambda r: r["tottime"], reverse=True)

    M = loops.tick_arrays(sc).step
    F = M.shape[1]
    r = np.ones((F, M.shape[3], mc))
    o = np.empty((F, M.shape[2], mc))

    def kernel() -> None:
        for k in range(M.shape[0]):
            np.matmul(M[k], r, out=o)

    return Profile(total_s=total, rows=rows[:top], kernel_s=min(call_times(kernel, repeats)))


# --------------------------------------------------------------------------- text


@dataclasses.dataclass(frozen=True)
class Results:
    """Everything one run measured."""

    cfg: Config
    quick: bool
    info: dict[str, str]
    load_start: float
    load_end: float
    elapsed_s: float
    ticks: int
    hyps: int
    sim1: Sim1
    previous: list[Previous]
    previous_rev: str  # the baseline commit, short hash
    baseline: Baseline
    points: list[Point]
    profile: Profile


def fmt_ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s"


def fmt_mib(b: float) -> str:
    return f"{b / 1024**2:.0f} MiB"


def table(headers: list[str], rows: list[list[str]]) -> str:
    """The engine's tables: padded, the first column left, the others right."""
    return report.table(headers, rows, align="l" + "r" * (len(headers) - 1), padded=True)


def table_sim1(s: Sim1, mc: int) -> str:
    n = len(s.warm)
    return table(["case", "wall, best", "wall, median", "CPU, best"], [
        ["offline bank + step maps (once per scenario)", fmt_ms(s.offline_s), "", ""],
        ["cold first call, compare=False (incl. offline bank)", fmt_ms(s.cold_s), "", ""],
        [f"warm, compare=False (PAC loop alone), {n} calls", fmt_ms(s.warm_s),
         fmt_ms(s.warm_median), fmt_ms(s.warm_cpu)],
        [f"warm, compare=True (3 closed loops), {n} calls", fmt_ms(min(s.compare)),
         fmt_ms(float(np.median(s.compare))), fmt_ms(s.compare_cpu)],
        [f"of which draw_noise({mc} runs), in both", fmt_ms(s.noise_s), "", ""],
    ])


def table_previous(prev: list[Previous], mc: int) -> str:
    return table(["case", "previous engine", "this engine", "speedup", "max abs difference"],
                 [[f"{p.case}, {mc} runs, compare={p.compare}", fmt_ms(p.old), fmt_ms(p.new),
                   f"{report.ratio(p.old, p.new):.2f}×", f"{p.diff:.1e}"] for p in prev])


def table_baseline(s: Sim1, b: Baseline, mc: int, repeats: int) -> str:
    nb, sp = b.runs, speedups(s, b, mc)
    return table(["implementation", f"timed on {nb} runs", "per run", f"{mc} runs", "speedup"], [
        [f"baseline: {b.filters} filter objects, one run at a time, best of {len(b.times)}",
         fmt_ms(b.best),
         fmt_ms(b.best / nb), fmt_ms(b.best / nb * mc) + " (scaled)", "1×"],
        [f"baseline, median of {len(b.times)}", fmt_ms(b.median), fmt_ms(b.median / nb),
         fmt_ms(b.median / nb * mc) + " (scaled)", "1×"],
        [f"engine, warm, best of {repeats}", "", fmt_ms(s.warm_s / mc), fmt_ms(s.warm_s),
         f"{sp['best']:.0f}× (best / best)"],
        [f"engine, warm, median of {repeats}", "", fmt_ms(s.warm_median / mc),
         fmt_ms(s.warm_median), f"{sp['median']:.0f}× (median / median)"],
        ["engine, cold (incl. offline bank)", "", fmt_ms(s.cold_s / mc), fmt_ms(s.cold_s),
         f"{sp['cold']:.0f}× (vs best baseline)"],
    ])


def table_scaling(points: list[Point], fit: tuple[float, float, float]) -> str:
    return table(["runs", "hyps", "warm wall", "warm CPU", "cold wall", "ns/(run·hyp·tick)",
                  "fit", "peak RSS", "RSS − baseline", "tracemalloc peak"], [
        [str(p.runs), str(p.hyps), fmt_ms(p.warm_s), fmt_ms(p.cpu_s), fmt_ms(p.cold_s),
         f"{p.warm_s / (p.runs * p.hyps * p.ticks) * 1e9:.0f}",
         fmt_ms(fit_eval(fit, p.runs, p.hyps)), fmt_mib(p.rss_peak),
         fmt_mib(p.rss_peak - p.rss_base), fmt_mib(p.tracemalloc_peak)] for p in points])


def fit_text(fit: tuple[float, float, float], ticks: int) -> str:
    a, c, b = fit
    return (f"a = {a * 1e3:.1f} ms ({a / ticks * 1e6:.0f} µs per tick), c = {c * 1e6:.0f} µs "
            f"per run ({c / ticks * 1e9:.0f} ns per run·tick), b = {b * 1e6:.1f} µs per "
            f"run·hypothesis ({b / ticks * 1e9:.1f} ns per run·hypothesis·tick)")


def table_profile(p: Profile) -> str:
    return table(["function (own time)", "ncalls", "tottime", "share", "cumtime"],
                 [[f"`{r['func']}`", str(r["ncalls"]), fmt_ms(r["tottime"]),
                   f"{100 * r['tottime'] / p.total_s:.0f} %", fmt_ms(r["cumtime"])]
                  for r in p.rows])


def table_targets(s: Sim1, b: Baseline, points: list[Point], mc: int, quick: bool) -> str:
    def cold_note(ok_warm: bool, cold: float, target: float) -> str:
        if quick or not ok_warm:
            return ""
        return " (cold too)" if cold <= target else " (warm; the cold first call is above)"

    sp = speedups(s, b, mc)
    ok_sim1 = s.warm_s <= TARGET_SIM1_S
    rows = [
        ["sim1, 100 runs, compare=False ≤ 30 ms",
         f"{fmt_ms(s.warm_s)} warm, {fmt_ms(s.cold_s)} cold",
         report.verdict(ok_sim1, quick) + cold_note(ok_sim1, s.cold_s, TARGET_SIM1_S)],
        ["speedup over the per-object baseline ≥ 100×",
         f"{sp['best']:.0f}× best, {sp['median']:.0f}× median, {sp['cold']:.0f}× cold engine",
         report.verdict(sp["best"] >= TARGET_SPEEDUP, quick)
         + ("" if quick or sp["median"] >= TARGET_SPEEDUP else " (best; median below)")],
    ]
    big = next((p for p in points if p.runs == 1000 and p.hyps == 64), None)
    if big is None:
        rows.append(["1000 × 64 × 600 targets", "not run (--quick)", "—"])
    else:
        ok_t = big.warm_s <= TARGET_BIG_S
        rows += [
            ["1000 runs × 64 hyps × 600 ticks ≤ 3 s",
             f"{fmt_ms(big.warm_s)} warm, {fmt_ms(big.cold_s)} cold",
             report.verdict(ok_t, quick) + cold_note(ok_t, big.cold_s, TARGET_BIG_S)],
            ["1000 runs × 64 hyps × 600 ticks ≤ 2 GB", f"{fmt_mib(big.rss_peak)} peak RSS",
             report.verdict(big.rss_peak <= TARGET_BIG_BYTES, quick)],
        ]
    return table(["target", "measured", "verdict"], rows)


def render_section(r: Results) -> str:
    """The section "## In-process engine" (bench/templates/engine.md)."""
    s, b, p, mc, S = r.sim1, r.baseline, r.profile, r.cfg.mc, r.ticks
    sp = speedups(s, b, mc)
    fit = fit_cost(r.points)
    return report.render_template(
        "engine.md",
        mode=" (--quick: tiny sizes, not the reference numbers)" if r.quick else "",
        machine=report.machine_list(r.info, MACHINE),
        load_start=f"{r.load_start:.2f}", load_end=f"{r.load_end:.2f}",
        elapsed=f"{r.elapsed_s:.0f}", mc=mc, ticks=S, hyps=r.hyps,
        table_sim1=table_sim1(s, mc), repeats=r.cfg.engine_repeats,
        table_previous=table_previous(r.previous, mc), previous_rev=r.previous_rev,
        previous_passes=PREVIOUS_PASSES,
        baseline_last=b.runs - 1, deviation=f"{b.deviation:.1e}", baseline_runs=b.runs,
        table_baseline=table_baseline(s, b, mc, r.cfg.engine_repeats),
        speedup=f"{sp['best']:.0f}", speedup_median=f"{sp['median']:.0f}",
        speedup_cold=f"{sp['cold']:.0f}",
        baseline_step_us=f"{b.best / b.runs / (b.ticks * b.filters) * 1e6:.0f}",
        scale_repeats=r.cfg.scale_repeats, scale_passes=r.cfg.scale_passes,
        rss_base=fmt_mib(r.points[0].rss_base), posterior_size=fmt_mib(1000 * S * 64 * 8),
        table_scaling=table_scaling(r.points, fit), fit=fit_text(fit, S),
        profile_total=fmt_ms(p.total_s), kernel=fmt_ms(p.kernel_s),
        table_profile=table_profile(p),
        top3=", ".join(f"`{row['func']}` {100 * row['tottime'] / p.total_s:.0f} %"
                       for row in p.rows[:3]),
        noise=fmt_ms(s.noise_s), warm=fmt_ms(s.warm_s),
        kernel_share=f"{100 * p.kernel_s / s.warm_s:.0f}", tick_us=f"{1e6 * s.warm_s / S:.0f}",
        table_targets=table_targets(s, b, r.points, mc, r.quick))


def plot(points: list[Point], fit: tuple[float, float, float], ticks: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    a, c, b = fit
    for j, runs in enumerate(sorted({p.runs for p in points})):
        sel = [p for p in points if p.runs == runs]
        xs = np.array([p.runs * p.hyps for p in sel], dtype=float)
        marker = "os^v"[j % 4]
        ax.plot(xs, [p.warm_s for p in sel], marker, color="C0", ls="-",
                label=f"{runs} runs, warm (best of N)")
        ax.plot(xs, [p.cold_s for p in sel], marker, color="C1", ls=":", mfc="none",
                label=f"{runs} runs, cold (builds offline bank)")
        hh = np.geomspace(min(p.hyps for p in sel) * 0.8, max(p.hyps for p in sel) * 1.25)
        ax.plot(runs * hh, fit_eval(fit, runs, hh), color="0.5", lw=1,
                label=(f"fit {a * 1e3:.0f} ms + {c * 1e6:.0f} µs·runs + "
                       f"{b * 1e9 / ticks:.1f} ns·runs·hyps·ticks") if j == 0 else None)
        for p in sel:
            ax.annotate(f"H={p.hyps}", (p.runs * p.hyps, p.warm_s),
                        textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.axhline(TARGET_BIG_S, color="C3", lw=0.8, ls="--", label="target 3 s (1000 × 64)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("runs × hypotheses")
    ax.set_ylabel("wall time [s]")
    ax.set_title(f"pac.engine.simulate.simulate, sim1, {ticks} ticks, compare=False")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


# --------------------------------------------------------------------------- main


def moving_case(mc: int, repeats: int, duration: float | None = None) -> str:
    """sim3 (a moving bank, docs/moving-bank.md) × ``mc`` runs against sim2 × ``mc`` (the
    fixed bank), best of ``repeats`` warm calls each, measured in this process, compare=False:
    the engine's time and ratio, with sim3's identification time and windowed costs (from a
    compare=True call)."""
    sc3, sc2 = load_scenario("sim3", duration), load_scenario("sim2", duration)
    t3 = min(call_times(lambda: sim_mod.simulate(sc3, mc=mc, seed=0, compare=False), repeats))
    t2 = min(call_times(lambda: sim_mod.simulate(sc2, mc=mc, seed=0, compare=False), repeats))
    bank = sim_mod.simulate(sc3, mc=mc, seed=0).summary["bank"]
    last, window = bank["identification"][-1], bank["cost_after_identification"]
    text = (f"sim3 × {mc}: {fmt_ms(t3)} (sim2 × {mc}: {fmt_ms(t2)}, ratio {t3 / t2:.1f}); "
            f"held after {last['time_to_held_s']} s, mass ≥ 0.9 after {last['time_to_p90_s']} s "
            f"of the change; {bank['moves_total']} moves")
    if window.get("t_from_s") is not None:
        text += (f"; cost from {window['t_from_s']:g} s over known_J: moving "
                 f"{window['adaptive_over_known_J']:.4f}, fixed bank "
                 f"{window['fixed_bank_over_known_J']:.4f}")
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (a few seconds)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where benchmarks.md and figures/ go (default: the repo's docs/ for a "
                         "full run, a temporary directory with --quick)")
    ap.add_argument("--baseline", default=DEFAULT_REV, metavar="REV",
                    help="the commit whose engine the table 'previous engine' times "
                         "(default: %(default)s, the engine before the per-tick precomputation)")
    ap.add_argument("--moving", action="store_true",
                    help="the moving-bank case alone (sim3 × 100 against sim2 × 100), printed")
    ap.add_argument("--one", nargs=2, type=int, metavar=("RUNS", "HYPS"), help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=60.0, help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.one:
        point = run_one(args.one[0], args.one[1], args.duration, args.repeats)
        print(json.dumps(dataclasses.asdict(point)))
        return 0
    if args.moving:
        print(moving_case(10 if args.quick else 100, 1 if args.quick else 3,
                          10.0 if args.quick else None))
        return 0

    cfg = QUICK if args.quick else FULL
    out_dir: Path = args.out_dir or (
        Path(tempfile.mkdtemp(prefix="bench_engine_")) if args.quick else report.DOCS)
    started = time.perf_counter()
    load_start = report.load1()
    info = report.machine_info()
    print("machine: " + ", ".join(f"{k}={info[k]}" for k in MACHINE))
    print(f"load average at start: {load_start:.2f} (1 min)")
    mc = cfg.mc

    sc = with_duration(load_scenario("sim1"), cfg.duration)
    S, H = sc.steps, len(sc.hypotheses)
    s1, eng = measure_sim1(sc, mc, cfg.engine_repeats)
    print(f"\n1. sim1, {S} ticks, {H} hypotheses, {mc} runs")
    print(table_sim1(s1, mc))
    with checkout(args.baseline) as tree:
        prev = [against_previous(tree, name, cfg.duration, mc, c, cfg.engine_repeats)
                for name in ("sim1", "sim2") for c in (False, True)]
    print(f"against the engine at {describe(args.baseline)}:")
    print(table_previous(prev, mc))

    print("\nmoving bank: " + moving_case(mc, min(cfg.engine_repeats, 3),
                                           cfg.duration if args.quick else None))

    base = measure_baseline(sc, eng, cfg.baseline_runs, cfg.baseline_repeats)
    print(f"\n2. baseline reproduces the engine on runs 0..{base.runs - 1} "
          f"(u, u_desired, posterior, x_hat, x_true; rtol 1e-9): max |Δu|/max|u| = "
          f"{base.deviation:.1e}")
    print(table_baseline(s1, base, mc, cfg.engine_repeats))

    print(f"\n3. scaling, each configuration in a fresh subprocess ({S} ticks, compare=False)")
    grid = [(runs, hyps) for runs in cfg.scale_runs for hyps in cfg.scale_hyps]
    passes: dict[tuple[int, int], list[Point]] = {g: [] for g in grid}
    for i in range(cfg.scale_passes):
        for runs, hyps in grid:
            p = run_subprocess(runs, hyps, cfg)
            passes[runs, hyps].append(p)
            print(f"   pass {i + 1}: runs={runs:5d} hyps={hyps:3d}: warm {fmt_ms(p.warm_s)}, "
                  f"cold {fmt_ms(p.cold_s)}, peak RSS {fmt_mib(p.rss_peak)}", flush=True)
    points = [best_of_passes(passes[g]) for g in grid]
    fit = fit_cost(points)
    print(table_scaling(points, fit))
    print(f"time ≈ a + c·runs + b·runs·hyps with {fit_text(fit, S)}")
    print(f"interpreter baseline RSS (python + numpy + scipy + pac): "
          f"{fmt_mib(points[0].rss_base)}")

    prof = profile_sim1(sc, mc, cfg.engine_repeats)
    print(f"\nprofile of one warm sim1 call ({mc} runs, compare=False), total "
          f"{fmt_ms(prof.total_s)} under cProfile:")
    print(table_profile(prof))
    print(f"the batched step M[k] @ r alone, {S} ticks: {fmt_ms(prof.kernel_s)}")

    print("\ntargets:")
    print(table_targets(s1, base, points, mc, args.quick))

    results = Results(cfg=cfg, quick=args.quick, info=info, load_start=load_start,
                      load_end=report.load1(), elapsed_s=time.perf_counter() - started,
                      ticks=S, hyps=H, sim1=s1, previous=prev,
                      previous_rev=describe(args.baseline), baseline=base, points=points,
                      profile=prof)
    fig_path = out_dir / "figures" / "engine_scaling.png"
    plot(points, fit, S, fig_path)
    report.write_section(out_dir / "benchmarks.md", render_section(results))
    print(f"\nwrote {fig_path} and the '## In-process engine' section of "
          f"{out_dir / 'benchmarks.md'} ({results.elapsed_s:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
