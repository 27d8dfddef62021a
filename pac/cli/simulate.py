"""Run the in-process engine: M Monte Carlo runs vectorized, the reference for the paper's
Simulations I and II and for the distributed loop.

Writes DIR/summary.json and DIR/runs.npz (docs/architecture.md §6) and, with --figures, the paper's
figures 2-11 as PNG. SCENARIO is a built-in name (sim1, sim2) or a TOML file.

examples:
  pac simulate sim1 --mc 100 --out out/sim1 --figures
  pac simulate my_scenario.toml --mc 1000 --seed 7 --duration 30 --out out/mine
"""

from __future__ import annotations

import argparse

from pac.core import scenario
from pac.engine import outputs
from pac.engine.progress import progress_bar
from pac.engine.simulate import simulate
from pac.runtime import positive_float, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--mc", type=positive_int, default=100, help="Monte Carlo runs (default 100)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default out/<scenario>)")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length")
    p.add_argument("--figures", action="store_true", help="also write figures 2-11 as PNG")
    p.add_argument("--no-compare", action="store_true",
                   help="skip the known-J and nominal closed loops used for the cost comparison")


def run(args: argparse.Namespace) -> int:
    sc = scenario.load(args.scenario, args.duration)
    out_dir = args.out or f"out/{sc.name}"
    with progress_bar(f"{sc.name}: {args.mc} runs") as bar:
        sim = simulate(sc, mc=args.mc, seed=args.seed, compare=not args.no_compare, progress=bar)
    outputs.write(out_dir, sim.arrays, sim.summary)
    print_summary(sim.summary, out_dir)
    if args.figures:
        from pac.engine.figures import write_figures

        for path in write_figures(sim.arrays, sim.summary, out_dir):
            print(f"  figure {path}")
    return 0


def print_summary(summary: dict[str, object], out_dir: str) -> None:
    s = summary
    print(f"{s['scenario']}: {s['engine']} engine, {s['mc']} runs x {s['steps']} ticks "
          f"in {float(s['wall_s']):.3f} s (seed {s['seed']}) -> {out_dir}")  # type: ignore[arg-type]
    for seg in s["segments"]:  # type: ignore[attr-defined]
        def fmt(v: object) -> str:
            return "never" if v is None else f"{v:.1f} s"

        print(f"  from t = {seg['t_start_s']:g} s, true J = {seg['J_true']:g} ({seg['true_id']}): "
              f"largest after {fmt(seg['time_to_largest_s'])}, "
              f">= 0.9 after {fmt(seg['time_to_p90_s'])}")
    print(f"  heading estimate MSE (eq. 10, mean over ticks): "
          f"{s['heading_estimate_mse_deg2']:.4g} deg²")
    print(f"  rms(u - u of the known_J controller): {s['control_rms_error_vs_known_J_V']:.4g} V")
    cost = s.get("cost")
    if isinstance(cost, dict):
        parts = [f"{k} {v['mean']:.4g}" for k, v in cost.items() if isinstance(v, dict)]
        print("  eq. (4) cost, mean over runs: " + ", ".join(parts))
