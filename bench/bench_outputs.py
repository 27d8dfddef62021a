"""Models of p measured outputs (docs/models.md, "Several outputs"): the engine's time per
run for one output before and after the filter learned p outputs, and for two.

    .venv/bin/python bench/bench_outputs.py                  # docs/benchmarks.md
    .venv/bin/python bench/bench_outputs.py --quick          # fewer calls, prints only
    .venv/bin/python bench/bench_outputs.py --baseline REV   # another "before" (default main)

Each case is ``pac.simulate`` with the comparison loops, warm, best of the calls of
PASSES passes in fresh interpreters (``bench/side.py engine``), the baseline's tree and this
one alternating so that both see the same load. p = 1: sim1 and remus-depth, at the
baseline (a detached worktree of REV: its scalar filter) and here, with the largest
difference of their output arrays (0: the same bits). p = 2: remus-depth-pitch, the same
vehicle, bank and noise draws as remus-depth but measuring depth and pitch, here only.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import report  # bench/ is on sys.path when run as a script
from baseline import checkout, describe, side

from pac.core import scenario

PASSES = 3
CASES = (("sim1", 1), ("remus-depth", 1), ("remus-depth-pitch", 2))
COLUMNS = ("scenario", "p", "runs × ticks", "before [ms/run]", "after [ms/run]",
           "after / before", "max |Δ| of the arrays")


def best(tree: Path, case: str, mc: int, calls: int, out: str) -> float:
    """The best wall time of ``calls`` warm calls in one fresh interpreter of ``tree``."""
    duration = repr(scenario.load(case).duration)
    return float(min(side(tree, "engine", case, duration, str(mc), "True", str(calls), out)))


def main() -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--baseline", default="main", help="the commit before (default main)")
    args = ap.parse_args()
    mc, calls = (10, 2) if args.quick else (100, 3)
    load_start = report.load1()
    rows = []
    with checkout(args.baseline) as tree, tempfile.TemporaryDirectory() as tmp:
        for case, p in CASES:
            old, new = math.inf, math.inf
            for _ in range(PASSES):
                if p == 1:
                    old = min(old, best(tree, case, mc, calls, f"{tmp}/old.npz"))
                new = min(new, best(report.ROOT, case, mc, calls, f"{tmp}/new.npz"))
            with np.load(f"{tmp}/new.npz") as a:
                ticks = a["u"].shape[1]
                if p == 1:
                    with np.load(f"{tmp}/old.npz") as b:
                        diff = max(float(np.max(np.abs(a[k] - b[k]))) for k in b.files)
            rows.append([case, str(p), f"{mc} × {ticks}",
                         f"{1e3 * old / mc:.2f}" if p == 1 else "—",
                         f"{1e3 * new / mc:.2f}",
                         f"{new / old:.3f}" if p == 1 else "—",
                         f"{diff:g}" if p == 1 else "—"])
    load_end = report.load1()
    section = "\n".join([
        "## Models: several measured outputs",
        "",
        "Printed by `bench/bench_outputs.py`: `pac.simulate` with the comparison loops (three "
        f"closed loops per run), {mc} runs, seed 0, warm; the best of {calls} calls in each of "
        f"{PASSES} fresh interpreters per tree, \"before\" the engine at "
        f"{describe(args.baseline)} (one output, a scalar filter), \"after\" this tree, "
        f"alternating. Load average {load_start:.1f} at the start, {load_end:.1f} at the end "
        "(a shared machine: at a load far above its cores a ratio varies by tens of % from "
        "run to run; the last column, the same bits, says the arithmetic is the same).",
        "",
        report.table(COLUMNS, rows, align="lrrrrrr"),
        "",
        "With one output the filter does the scalar arithmetic (pac/core/kalman.py), so the "
        "arrays are the same bits; a model of p > 1 outputs adds the quadratic form "
        "νᵀ(½S⁻¹)ν per hypothesis and run on each tick (pac/engine/loops.py) and p − 1 inputs "
        "and outputs to each tick's affine map.",
    ])
    report.publish(section, None if args.quick else (args.out_dir or report.ROOT / "docs"))


if __name__ == "__main__":
    main()
