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

from pac import files
from pac.cli.summary import plural, print_summary
from pac.core import scenario
from pac.engine import outputs
from pac.engine.progress import progress_bar
from pac.engine.simulate import simulate
from pac.runtime import positive_float, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--mc", type=positive_int, default=100,
                   help="Monte Carlo runs (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default %(default)s)")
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
    files.check_writable(out_dir)  # before the engine runs
    with progress_bar(f"{sc.name}: {plural(args.mc, 'run')}") as bar:
        sim = simulate(sc, mc=args.mc, seed=args.seed, compare=not args.no_compare, progress=bar)
    outputs.write(out_dir, sim.arrays, sim.summary)
    print_summary(sim.summary, out_dir)
    if args.figures:
        from pac.engine.figures import write_figures

        for path in write_figures(sim.arrays, sim.summary, out_dir):
            print(f"  figure {path}")
    return 0

