"""Benchmark of the in-process engine (``pac.engine.simulate.simulate``).

    .venv/bin/python bench/bench_engine.py          # full run (~1 min), writes the docs
    .venv/bin/python bench/bench_engine.py --quick  # smoke test (seconds), writes to a tmp dir

Measured in one process (except the scaling grid, where every configuration runs in a fresh
subprocess so that its peak memory is its own):

1. Simulation I (sim1, 600 ticks, 100 runs): cold first call (offline bank not cached yet) and
   best-of-N warm wall time, with ``compare=False`` (the PAC loop alone) and ``compare=True``
   (three closed loops: adaptive, known-J, nominal); sim1 and sim2 against the previous engine
   (``bench/engine_before.py``), interleaved call by call, after checking they agree.
2. A baseline written here in the style of filterpy: one ``KalmanFilter`` object per hypothesis
   (plus the known-J and nominal reference filters the engine also runs), each computing its
   covariance online every step, a plain-python log-domain posterior with the floor, stepped one
   run at a time. It is checked to reproduce the engine's trajectories before it is timed.
3. Scaling over runs x hypotheses (grid J0·linspace(1, 4, H)): wall time and peak memory.
4. The figure ``docs/figures/engine_scaling.png`` and the section "## In-process engine" of
   ``docs/benchmarks.md`` (other sections of that file are left untouched).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import math
import os
import platform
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

import engine_before  # bench/ is on sys.path when run as a script
import numpy as np
from docsection import replace_section

import pac.engine.summary  # noqa: F401  (imported by simulate() on first call; keep it out of "cold")
from pac.core import bank as bank_mod
from pac.core import model
from pac.core.scenario import Hypothesis, Scenario
from pac.core.scenario import load as load_scenario
from pac.engine import simulate as sim_mod

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## In-process engine"
TARGET_SIM1_S = 0.030
TARGET_SPEEDUP = 100.0
TARGET_BIG_S = 3.0
TARGET_BIG_BYTES = 2 * 1024**3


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


def best_of(fn: Callable[[], Any], n: int) -> tuple[float, list[float]]:
    """Best (minimum) wall time of n calls, and all of them."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), times


def best_cpu(fn: Callable[[], Any], n: int) -> float:
    """Best process CPU time (all threads) of n calls: less sensitive to other processes
    competing for the cores than wall time."""
    best = math.inf
    for _ in range(n):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def sim1(duration: float) -> Scenario:
    sc = load_scenario("sim1")
    return sc if math.isclose(sc.duration, duration) else sc.with_duration(duration)


def hypothesis_grid(sc: Scenario, n: int) -> Scenario:
    """The scenario with n hypotheses J0·linspace(1, 4, n) (same damping C)."""
    hyps = tuple(
        Hypothesis(f"j{i + 1}", float(sc.J_nominal * f), sc.C)
        for i, f in enumerate(np.linspace(1.0, 4.0, n))
    )
    return dataclasses.replace(sc, hypotheses=hyps)


def clear_engine_cache() -> None:
    sim_mod.reference_bank.cache_clear()
    sim_mod.step_maps.cache_clear()
    sim_mod.tick_arrays.cache_clear()


def against_previous(sc: Scenario, mc: int, compare: bool, n: int) -> dict[str, float]:
    """Best-of-n wall time of the engine and of the previous one (bench/engine_before.py),
    alternating call by call so that both see the same machine load; and the largest
    absolute difference of their output arrays."""
    new = sim_mod.simulate(sc, mc=mc, seed=0, compare=compare)
    old = engine_before.simulate(sc, mc=mc, seed=0, compare=compare)
    diff = max(float(np.max(np.abs(new[k] - old[k]))) for k in new.arrays)
    t_new, t_old = math.inf, math.inf
    for _ in range(n):
        t0 = time.perf_counter()
        sim_mod.simulate(sc, mc=mc, seed=0, compare=compare)
        t1 = time.perf_counter()
        engine_before.simulate(sc, mc=mc, seed=0, compare=compare)
        t_new, t_old = min(t_new, t1 - t0), min(t_old, time.perf_counter() - t1)
    return {"new": t_new, "old": t_old, "diff": diff}


# --------------------------------------------------------------------------- baseline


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
    Hm = model.MEASUREMENT_MATRIX[None, :]
    Qd = bank_mod.noise_covariance(sc)
    R = np.array([[sc.R]])
    P0 = np.array(sc.P0)
    x0_hat = np.asarray(sc.x0_hat, dtype=float)[:, None]
    x_ref = sim_mod.command_reference(sc)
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
        noise = sim_mod.draw_noise(sc, seed, range(m, m + 1))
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


def check_baseline(eng: sim_mod.Simulation, base: dict[str, np.ndarray], runs: range) -> float:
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


# --------------------------------------------------------------------------- one configuration


def run_one(runs: int, hyps: int, duration: float, repeats: int) -> dict[str, Any]:
    """Executed in a fresh subprocess (``--one``): time and memory of one configuration."""
    rss_base = maxrss_bytes()  # interpreter + numpy + scipy + pac imported, nothing run
    sc = hypothesis_grid(sim1(duration), hyps)
    t0 = time.perf_counter()
    sim_mod.simulate(sc, mc=runs, seed=0, compare=False)
    cold = time.perf_counter() - t0
    warm, _ = best_of(lambda: sim_mod.simulate(sc, mc=runs, seed=0, compare=False), repeats)
    cpu = best_cpu(lambda: sim_mod.simulate(sc, mc=runs, seed=0, compare=False), repeats)
    rss_peak = maxrss_bytes()
    tracemalloc.start()
    sim_mod.simulate(sc, mc=runs, seed=0, compare=False)
    _, tm_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "runs": runs, "hyps": hyps, "ticks": sc.steps, "cold_s": cold, "warm_s": warm, "cpu_s": cpu,
        "rss_base": rss_base, "rss_peak": rss_peak, "tracemalloc_peak": tm_peak,
    }


def run_subprocess(runs: int, hyps: int, cfg: Config) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(runs), str(hyps),
           "--duration", str(cfg.duration), "--repeats", str(cfg.scale_repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr}")
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


# --------------------------------------------------------------------------- machine, profile


def machine_info() -> dict[str, str]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    blas = "unknown"
    try:
        cfg = np.show_config(mode="dicts")  # type: ignore[func-returns-value]
        b = cfg["Build Dependencies"]["blas"]
        blas = f"{b.get('name')} {b.get('version')}"
        if b.get("openblas configuration"):
            blas += f" ({b['openblas configuration']})"
    except Exception:  # older numpy: no mode="dicts"
        pass
    try:
        import threadpoolctl  # type: ignore[import-not-found]

        pools = threadpoolctl.threadpool_info()
        blas += "; threadpoolctl: " + ", ".join(
            f"{p.get('internal_api')} {p.get('version')} {p.get('num_threads')} threads"
            for p in pools
        )
    except ImportError:
        blas += "; threadpoolctl not installed"
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "nproc": str(affinity),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "blas": blas,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "(unset)"),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "(unset)"),
        "platform": platform.platform(),
    }


def profile_sim1(sc: Scenario, mc: int, top: int = 10) -> tuple[float, list[dict[str, Any]]]:
    """cProfile of one warm ``simulate(sc, mc, compare=False)``; top entries by own time."""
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
    return total, rows[:top]


def matmul_kernel_time(sc: Scenario, mc: int, repeats: int) -> float:
    """The engine's central kernel alone: ``M[k] @ r`` for every tick, shapes as in simulate."""
    M = sim_mod.tick_arrays(sc).step
    F = M.shape[1]
    r = np.ones((F, M.shape[3], mc))
    o = np.empty((F, M.shape[2], mc))

    def kernel() -> None:
        for k in range(M.shape[0]):
            np.matmul(M[k], r, out=o)

    return best_of(kernel, repeats)[0]


# --------------------------------------------------------------------------- report


def fmt_ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s"


def fmt_mib(b: float) -> str:
    return f"{b / 1024**2:.0f} MiB"


def table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = [
        "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                          for i, (c, w) in enumerate(zip(r, widths, strict=True))) + " |"
        for r in rows
    ]
    return "\n".join([line, sep, *body])


def fit_cost(points: list[dict[str, Any]]) -> tuple[float, float, float]:
    """Least squares on the warm times, in relative error (each row weighted by 1/time, so
    the small configurations count as much as the large ones):

        time ≈ a + c·runs + b·runs·hyps

    a: per-tick call overhead × ticks; c: per-run work (noise drawing, plant, outputs);
    b: per run·hypothesis work (filter step, likelihood, posterior, fusion)."""
    R = np.array([p["runs"] for p in points], dtype=float)
    RH = np.array([p["runs"] * p["hyps"] for p in points], dtype=float)
    y = np.array([p["warm_s"] for p in points])
    A = np.stack([np.ones_like(R), R, RH], axis=1) / y[:, None]
    (a, c, b), *_ = np.linalg.lstsq(A, np.ones_like(y), rcond=None)
    return float(a), float(c), float(b)


def fit_eval(fit: tuple[float, float, float], runs: float, hyps: float) -> float:
    a, c, b = fit
    return a + c * runs + b * runs * hyps


def plot(
    points: list[dict[str, Any]], fit: tuple[float, float, float], ticks: int, path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    a, c, b = fit
    for j, runs in enumerate(sorted({p["runs"] for p in points})):
        sel = [p for p in points if p["runs"] == runs]
        xs = np.array([p["runs"] * p["hyps"] for p in sel], dtype=float)
        marker = "os^v"[j % 4]
        ax.plot(xs, [p["warm_s"] for p in sel], marker, color="C0", ls="-",
                label=f"{runs} runs, warm (best of N)")
        ax.plot(xs, [p["cold_s"] for p in sel], marker, color="C1", ls=":", mfc="none",
                label=f"{runs} runs, cold (builds offline bank)")
        hh = np.geomspace(min(p["hyps"] for p in sel) * 0.8, max(p["hyps"] for p in sel) * 1.25)
        ax.plot(runs * hh, fit_eval(fit, runs, hh), color="0.5", lw=1,
                label=(f"fit {a * 1e3:.0f} ms + {c * 1e6:.0f} µs·runs + "
                       f"{b * 1e9 / ticks:.1f} ns·runs·hyps·ticks") if j == 0 else None)
        for p in sel:
            ax.annotate(f"H={p['hyps']}", (p["runs"] * p["hyps"], p["warm_s"]),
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


def update_docs(path: Path, section: str) -> None:
    replace_section(path, SECTION, section)


QUICK_MODE = False


def cold_note(ok_warm: bool, cold: float, target: float) -> str:
    if QUICK_MODE or not ok_warm:
        return ""
    return " (cold too)" if cold <= target else " (warm; the cold first call is above)"


def verdict(ok: bool) -> str:
    if QUICK_MODE:
        return "n/a (--quick sizes)"
    return "**met**" if ok else "**NOT met**"


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (a few seconds)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where docs/benchmarks.md and docs/figures/ go (default: the repo's "
                         "docs/ for a full run, a temporary directory with --quick)")
    ap.add_argument("--one", nargs=2, type=int, metavar=("RUNS", "HYPS"), help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=60.0, help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.one:
        print(json.dumps(run_one(args.one[0], args.one[1], args.duration, args.repeats)))
        return 0

    global QUICK_MODE
    QUICK_MODE = args.quick
    cfg = QUICK if args.quick else FULL
    out_dir: Path = args.out_dir or (
        Path(tempfile.mkdtemp(prefix="bench_engine_")) if args.quick else ROOT / "docs"
    )
    started = time.perf_counter()
    load_start = os.getloadavg()
    info = machine_info()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print(f"load average at start: {load_start[0]:.2f} (1 min)")

    # ---------------------------------------------------------------- 1. sim1, 100 runs
    sc = sim1(cfg.duration)
    S, H = sc.steps, len(sc.hypotheses)
    mc = cfg.mc
    clear_engine_cache()
    t0 = time.perf_counter()
    sim_mod.tick_arrays(sc)
    offline_s = time.perf_counter() - t0
    clear_engine_cache()
    t0 = time.perf_counter()
    eng = sim_mod.simulate(sc, mc=mc, seed=0, compare=False)
    cold_s = time.perf_counter() - t0
    warm_s, warm_all = best_of(
        lambda: sim_mod.simulate(sc, mc=mc, seed=0, compare=False), cfg.engine_repeats)
    cmp_s, cmp_all = best_of(
        lambda: sim_mod.simulate(sc, mc=mc, seed=0, compare=True), cfg.engine_repeats)
    warm_cpu = best_cpu(
        lambda: sim_mod.simulate(sc, mc=mc, seed=0, compare=False), cfg.engine_repeats)
    cmp_cpu = best_cpu(
        lambda: sim_mod.simulate(sc, mc=mc, seed=0, compare=True), cfg.engine_repeats)
    noise_s, _ = best_of(lambda: sim_mod.draw_noise(sc, 0, mc), cfg.engine_repeats)
    eng_cmp = sim_mod.simulate(sc, mc=mc, seed=0, compare=True)
    assert np.array_equal(eng_cmp["u"], eng["u"]), "compare=True changed the adaptive loop"
    med_s = float(np.median(warm_all))
    print(f"\n1. sim1, {S} ticks, {H} hypotheses, {mc} runs")
    n = cfg.engine_repeats
    t1 = table(
        ["case", "wall, best", "wall, median", "CPU, best"],
        [
            ["offline bank + step maps (once per scenario)", fmt_ms(offline_s), "", ""],
            ["cold first call, compare=False (incl. offline bank)", fmt_ms(cold_s), "", ""],
            [f"warm, compare=False (PAC loop alone), {n} calls", fmt_ms(warm_s),
             fmt_ms(med_s), fmt_ms(warm_cpu)],
            [f"warm, compare=True (3 closed loops), {n} calls", fmt_ms(cmp_s),
             fmt_ms(float(np.median(cmp_all))), fmt_ms(cmp_cpu)],
            [f"of which draw_noise({mc} runs), in both", fmt_ms(noise_s), "", ""],
        ],
    )
    print(t1)
    sc2 = load_scenario("sim2")
    sc2 = sc2 if math.isclose(sc2.duration, cfg.duration) else sc2.with_duration(cfg.duration)
    prev = {(name, c): against_previous(s_, mc, c, cfg.engine_repeats)
            for name, s_ in (("sim1", sc), ("sim2", sc2)) for c in (False, True)}
    t1b = table(
        ["case", "previous engine", "this engine", "speedup", "max abs difference"],
        [[f"{name}, {mc} runs, compare={c}", fmt_ms(d["old"]), fmt_ms(d["new"]),
          f"{d['old'] / d['new']:.2f}×", f"{d['diff']:.1e}"] for (name, c), d in prev.items()],
    )
    print(t1b)

    # ---------------------------------------------------------------- 2. baseline
    mdl = baseline_models(sc)
    b_runs = range(cfg.baseline_runs)
    base = baseline(sc, mdl, 0, b_runs)
    dev = check_baseline(eng, base, b_runs)
    print(f"\n2. baseline reproduces the engine on runs 0..{b_runs.stop - 1} "
          f"(u, u_desired, posterior, x_hat, x_true; rtol 1e-9): max |Δu|/max|u| = {dev:.1e}")
    base_s, base_all = best_of(lambda: baseline(sc, mdl, 0, b_runs), cfg.baseline_repeats)
    nb = len(b_runs)
    base_med = float(np.median(base_all))
    base_mc = base_s / nb * mc
    speedup = base_mc / warm_s
    speedup_med = (base_med / nb * mc) / med_s
    speedup_cold = base_mc / cold_s
    base_step_us = base_s / nb / (S * (H + 2)) * 1e6
    t2 = table(
        ["implementation", f"timed on {nb} runs", "per run", f"{mc} runs", "speedup"],
        [
            [f"baseline: {H + 2} filter objects, one run at a time, best of "
             f"{cfg.baseline_repeats}", fmt_ms(base_s), fmt_ms(base_s / nb),
             fmt_ms(base_mc) + " (scaled)", "1×"],
            [f"baseline, median of {cfg.baseline_repeats}", fmt_ms(base_med),
             fmt_ms(base_med / nb), fmt_ms(base_med / nb * mc) + " (scaled)", "1×"],
            [f"engine, warm, best of {cfg.engine_repeats}", "", fmt_ms(warm_s / mc),
             fmt_ms(warm_s), f"{speedup:.0f}× (best / best)"],
            [f"engine, warm, median of {cfg.engine_repeats}", "", fmt_ms(med_s / mc),
             fmt_ms(med_s), f"{speedup_med:.0f}× (median / median)"],
            ["engine, cold (incl. offline bank)", "", fmt_ms(cold_s / mc), fmt_ms(cold_s),
             f"{speedup_cold:.0f}× (vs best baseline)"],
        ],
    )
    print(t2)

    # ---------------------------------------------------------------- 3. scaling
    print(f"\n3. scaling, each configuration in a fresh subprocess ({S} ticks, compare=False)")
    grid = [(runs, hyps) for runs in cfg.scale_runs for hyps in cfg.scale_hyps]
    passes: dict[tuple[int, int], list[dict[str, Any]]] = {g: [] for g in grid}
    for i in range(cfg.scale_passes):
        for runs, hyps in grid:
            p = run_subprocess(runs, hyps, cfg)
            passes[runs, hyps].append(p)
            print(f"   pass {i + 1}: runs={runs:5d} hyps={hyps:3d}: warm {fmt_ms(p['warm_s'])}, "
                  f"cold {fmt_ms(p['cold_s'])}, peak RSS {fmt_mib(p['rss_peak'])}", flush=True)
    # times: the best over the passes; memory: the largest
    points = []
    for g in grid:
        ps = passes[g]
        best = dict(ps[0])
        for key in ("cold_s", "warm_s", "cpu_s"):
            best[key] = min(p[key] for p in ps)
        for key in ("rss_peak", "tracemalloc_peak"):
            best[key] = max(p[key] for p in ps)
        best["rss_base"] = min(p["rss_base"] for p in ps)
        points.append(best)
    fit = fit_cost(points)
    a, c, b = fit
    rows3 = []
    for p in points:
        ns = p["warm_s"] / (p["runs"] * p["hyps"] * p["ticks"]) * 1e9
        rows3.append([
            str(p["runs"]), str(p["hyps"]), fmt_ms(p["warm_s"]), fmt_ms(p["cpu_s"]),
            fmt_ms(p["cold_s"]), f"{ns:.0f}", fmt_ms(fit_eval(fit, p["runs"], p["hyps"])),
            fmt_mib(p["rss_peak"]), fmt_mib(p["rss_peak"] - p["rss_base"]),
            fmt_mib(p["tracemalloc_peak"]),
        ])
    t3 = table(
        ["runs", "hyps", "warm wall", "warm CPU", "cold wall", "ns/(run·hyp·tick)",
         "fit", "peak RSS", "RSS − baseline", "tracemalloc peak"],
        rows3,
    )
    print(t3)
    rss_base = points[0]["rss_base"]
    fit_params = (f"a = {a * 1e3:.1f} ms "
                f"({a / S * 1e6:.0f} µs per tick), c = {c * 1e6:.0f} µs per run "
                f"({c / S * 1e9:.0f} ns per run·tick), b = {b * 1e6:.1f} µs per run·hypothesis "
                f"({b / S * 1e9:.1f} ns per run·hypothesis·tick)")
    print(f"time ≈ a + c·runs + b·runs·hyps with {fit_params}")
    print(f"interpreter baseline RSS (python + numpy + scipy + pac): {fmt_mib(rss_base)}")

    # ---------------------------------------------------------------- profile
    prof_total, prof_rows = profile_sim1(sc, mc)
    kernel_s = matmul_kernel_time(sc, mc, cfg.engine_repeats)
    t4 = table(
        ["function (own time)", "ncalls", "tottime", "share", "cumtime"],
        [[f"`{r['func']}`", str(r["ncalls"]), fmt_ms(r["tottime"]),
          f"{100 * r['tottime'] / prof_total:.0f} %", fmt_ms(r["cumtime"])] for r in prof_rows],
    )
    print(f"\nprofile of one warm sim1 call ({mc} runs, compare=False), total "
          f"{fmt_ms(prof_total)} under cProfile:")
    print(t4)
    print(f"the batched step M[k] @ r alone, {S} ticks: {fmt_ms(kernel_s)}")

    # ---------------------------------------------------------------- targets
    big = next((p for p in points if p["runs"] == 1000 and p["hyps"] == 64), None)
    ok_sim1 = warm_s <= TARGET_SIM1_S
    ok_speed = speedup >= TARGET_SPEEDUP
    targets = [
        ["sim1, 100 runs, compare=False ≤ 30 ms", f"{fmt_ms(warm_s)} warm, "
         f"{fmt_ms(cold_s)} cold", verdict(ok_sim1) + cold_note(ok_sim1, cold_s, TARGET_SIM1_S)],
        ["speedup over the per-object baseline ≥ 100×", f"{speedup:.0f}× best, "
         f"{speedup_med:.0f}× median, {speedup_cold:.0f}× cold engine",
         verdict(ok_speed) + ("" if QUICK_MODE or speedup_med >= TARGET_SPEEDUP else
                              " (best; median below)")],
    ]
    if big is not None:
        ok_t = big["warm_s"] <= TARGET_BIG_S
        ok_m = big["rss_peak"] <= TARGET_BIG_BYTES
        targets += [
            ["1000 runs × 64 hyps × 600 ticks ≤ 3 s",
             f"{fmt_ms(big['warm_s'])} warm, {fmt_ms(big['cold_s'])} cold",
             verdict(ok_t) + cold_note(ok_t, big["cold_s"], TARGET_BIG_S)],
            ["1000 runs × 64 hyps × 600 ticks ≤ 2 GB",
             f"{fmt_mib(big['rss_peak'])} peak RSS", verdict(ok_m)],
        ]
    else:
        targets.append(["1000 × 64 × 600 targets", "not run (--quick)", "—"])
    t5 = table(["target", "measured", "verdict"], targets)
    print("\ntargets:")
    print(t5)

    load_end = os.getloadavg()
    elapsed = time.perf_counter() - started

    # ---------------------------------------------------------------- figure + docs
    fig_path = out_dir / "figures" / "engine_scaling.png"
    plot(points, fit, S, fig_path)
    top3 = ", ".join(f"`{r['func']}` {100 * r['tottime'] / prof_total:.0f} %"
                     for r in prof_rows[:3])
    mode = " (--quick: tiny sizes, not the reference numbers)" if args.quick else ""
    machine_lines = "\n".join(f"- {k}: {v}" for k, v in info.items())
    section = f"""{SECTION}

Measured by `bench/bench_engine.py`{mode}: `pac.engine.simulate.simulate` (the vectorized engine:
runs × filters in one batch, one affine step per tick built from the offline bank) against a
filterpy-style baseline, all in one process, and its scaling in fresh subprocesses.

### Machine

{machine_lines}
- load average (1 min) at start / end of the run: {load_start[0]:.2f} / {load_end[0]:.2f}
  (the benchmark itself accounts for ≈ 1; this is a shared 2-core machine where other work
  runs at the same time and shows up as noise, which is why the tables report the best of N
  repeats and the CPU time next to the wall time)

### How to reproduce

```
make bench                                  # = .venv/bin/python bench/bench_engine.py
.venv/bin/python bench/bench_engine.py --quick   # smoke test, writes to a temporary directory
```

The full run takes about {elapsed:.0f} s; it prints the tables below and rewrites this section
and `docs/figures/engine_scaling.png` (other sections of this file are left alone).

### 1. Simulation I, {mc} runs

sim1 ({S} ticks, {H} hypotheses J0·{{1, 2, 3, 4}}), seed 0. "Cold" is the first call in the
process: it builds the offline bank (Kalman covariance/gain and LQ gain sequences of the
{H} hypotheses plus the known-J and nominal filters, and the per-tick affine maps), which is
then cached per scenario (paper §V). "Warm" calls reuse it. Every call includes drawing the
noise (`pac.engine.simulate.draw_noise`, a per-run generator seeded with [seed, run]) and computing
the outputs and summary. `compare=True` closes three loops on the same noise (adaptive, known-J
"desired", nominal), i.e. a batch three times as large. "CPU" is the best process CPU time
(all threads) of the same number of calls, which other processes competing for the two cores
disturb less than wall time (it can exceed the wall time where OpenBLAS wakes its second
thread).

{t1}

Against the previous engine (`bench/engine_before.py`: the same affine filter step, then the
likelihood, the log-domain posterior, the fusion and the plant through the general `pac`
functions, ≈ 40 numpy calls and a dozen temporary arrays per tick), best of
{cfg.engine_repeats} calls each, the two engines alternating call by call so that both see the
same load; "max abs difference" is over every output array (u, x_true, x_hat, posterior, …).
Absolute times depend on the host and on what else runs on it (this is a shared machine); the
ratio, measured call by call in the same process, is the number to compare across runs:

{t1b}

What changed: everything that depends on no measurement is an array indexed by tick
(`pac.engine.simulate.TickArrays`: the affine filter steps, the true model as one 3 × 4 matrix,
1/(2S)
and (2πS)^(−½) of eq. (7)); the posterior with the floor is computed in the linear domain in
place (`pac.core.partition.floored_update`: eq. (6), the floor, no log/exp round trip); runs are on
the last axis, so every quantity of a tick is a contiguous row; the histories the engine
returns are its state (no per-tick copies into outputs), written with `out=`; the three closed
loops are rows of one batch, and the likelihood, posterior and fused estimate are computed for
the adaptive rows only. ≈ 20 numpy calls per tick, none allocating more than a row.

### 2. Against a bank of per-hypothesis filter objects

The baseline (in `bench/bench_engine.py`) is what one would write with filterpy: a
`KalmanFilter` object per filter with `x, P, F, B, Q, H, R` and `predict(u)` / `update(z)`
computing the covariance online every step (`P = FPFᵀ + Q`; `S = HPHᵀ + R`, `K = PHᵀS⁻¹`,
Joseph update, log-likelihood from y and S), the same {H} hypotheses plus the known-J and
nominal reference filters the engine also runs, offline LQ gain sequences
(`pac.core.lqg.finite_horizon_gains` via `pac.core.bank.lq_gains`), a plain-python log-domain
posterior
update with the floor 1e-3, the same plant and the same noise (`pac.engine.simulate.draw_noise`),
looping `for run: for tick: for filter`. It is leaner than filterpy itself (no prior/posterior
copies, no scipy logpdf), so the speedup is if anything understated.

Before timing, the baseline's u, known-J control, posterior, fused estimate and true state on
runs 0..{b_runs.stop - 1} are asserted equal to the engine's 100-run output
(`np.testing.assert_allclose`, rtol 1e-9, atol 1e-9·max|·|); the largest deviation of u is
{dev:.1e} of max|u|. The baseline is timed on {len(b_runs)} runs and scaled linearly to {mc}
(runs are independent and the per-run work is identical, so it is linear by construction).

{t2}

Speedup for {mc} runs: **{speedup:.0f}×** (best warm engine call against the best baseline
repeat), {speedup_med:.0f}× median against median, {speedup_cold:.0f}× for the cold engine
(offline bank included; the baseline's offline models and gains are excluded from its time).
At this size the engine's best CPU time equals its wall time (table 1): it runs on one core,
so the ratio is not a parallelism effect. It is a few numpy calls per tick for all runs and
filters at once against a dozen small numpy calls per filter, tick and run (≈
{base_step_us:.0f} µs per filter step in the baseline, posterior and plant included).

### 3. Scaling with runs × hypotheses

Hypotheses J0·linspace(1, 4, H), true J = J0, {S} ticks, `compare=False`. Each configuration
runs in a fresh subprocess (`bench_engine.py --one RUNS HYPS`): one cold call, then the best of
{cfg.scale_repeats} warm calls (wall; "warm CPU" is the best process CPU time of another
{cfg.scale_repeats}); the grid is run {cfg.scale_passes} times, interleaved, and each time
column is the best over the passes (memory: the largest). Memory: "peak RSS" is
`getrusage(RUSAGE_SELF).ru_maxrss` of that subprocess at the end of the timed calls;
"RSS − baseline" subtracts ru_maxrss read right after the imports (python + numpy + scipy +
pac: {fmt_mib(rss_base)}); "tracemalloc peak" is the peak of traced allocations (numpy reports
its buffers to tracemalloc) over one more warm call, i.e. the engine's own arrays. The largest
is the stored posterior, runs × ticks × H doubles: {fmt_mib(1000 * S * 64 * 8)} at 1000 × 64.

{t3}

Cost grows linearly in runs and in runs × hypotheses. Least squares on the warm wall times, in
relative error, of the model time ≈ a + c·runs + b·runs·hyps ("fit" column) gives
{fit_params}.

Per tick the engine does one batched (H + 2) × 5 × 6 by 6 × runs product plus
O(runs·H) element-wise work for the likelihoods, the posterior and the fusion (b); O(runs) work
for the plant, the measurement, the stored outputs, and the per-run Python loop of
`draw_noise` (c); the constant a is the fixed per-call overhead of the ≈ 20 numpy operations
of every tick, which dominates the small configurations. The "ns/(run·hyp·tick)" column is the
plain ratio warm time / (runs·hyps·ticks): it falls with size as the fixed and per-run costs
are amortized. The "cold" column adds the offline bank of H + 2 filters (the
covariance recursion and backward Riccati are vectorized over filters, so it grows slowly with
H) and first-touch page faults of the output arrays.

![engine scaling](figures/engine_scaling.png)

### Where the time goes

cProfile of one warm sim1 call ({mc} runs, compare=False): {fmt_ms(prof_total)} under the
profiler, top entries by own time. The ufuncs called with `out=` and the matrix products are
C functions cProfile does not list separately, so it books them to their Python caller
(`simulate`, `floored_update`, `fuse_control`); timed alone, the {S} batched step products
`M[k] @ r` take {fmt_ms(kernel_s)}.

{t4}

Largest entries: {top3}. `simulate` is the loop with its matrix products and element-wise
ufuncs; `ufunc.reduce` is the min/sum reductions of the posterior and the sums of the fusion
(eq. 5) and of the fused estimate; `draw_noise` is the per-run generator loop
({fmt_ms(noise_s)} for {mc} runs outside the profiler), `ascontiguousarray` the copies of the
tick-major histories into the run-major output arrays, once per call. The batched filter step
itself — the arithmetic the engine exists for — is {fmt_ms(kernel_s)} of the
{fmt_ms(warm_s)} warm call ({100 * kernel_s / warm_s:.0f} %). At 100 runs × 4 hypotheses the
arrays are small ((4 + 2) × 6 × 100), so the engine is still bound by the fixed per-call
overhead of its ≈ 20 numpy operations per tick (≈ {1e6 * warm_s / S:.0f} µs per tick for all
runs, noise and outputs included), not by arithmetic; the per-element cost only takes over at
thousands of run·hypotheses (section 3).

### Targets

{t5}
"""
    update_docs(out_dir / "benchmarks.md", section)
    print(f"\nwrote {fig_path} and the '{SECTION}' section of {out_dir / 'benchmarks.md'} "
          f"({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
