"""The distributed loop of any model (docs/models.md, "Distributed loop"): what carrying
n-vectors on the wire (protocol version 3) costs sim1's lockstep loop, and the tick rate of
the other models' loops.

    .venv/bin/python bench/bench_model_loop.py                   # 5 passes a side, writes docs
    .venv/bin/python bench/bench_model_loop.py --quick           # 1 pass, prints only
    .venv/bin/python bench/bench_model_loop.py --baseline REV    # before = the loop at REV

Each run is ``bench/side.py lockstep``: a fault-free ``pac run --lockstep`` of one tree's
``pac`` in a fresh interpreter (``baseline.side``), its rate (S − 1) / (last − first
``published_monotonic``) of the plant's record, so that process startup is excluded, as in
bench_loop.py. sim1 (600 ticks, seed 0) runs alternately at the baseline commit and in the
working tree, so that both sides see the same load; then each other model's scenario runs in
the working tree alone (it has no baseline: ``pac run`` refused it). Every run's largest
difference from the engine with the same seed (z, u, x_hat, posterior) is printed next to it.
Writes the section "## Models: the distributed loop" of docs/benchmarks.md.
"""

from __future__ import annotations

import statistics
import tempfile
from pathlib import Path
from typing import Any

import baseline  # bench/ is on sys.path when run as a script
import report

SECTION = "## Models: the distributed loop"
CODEC_CALLS = 3000
#: (message, step) rows of ``bench/side.py wire`` quoted
CODEC_ROWS = (("WorkerReport", "… with the scenario's bounds"),
              ("FusionControl", "… with the scenario's bounds"),
              ("FusionState", "… with the scenario's bounds"),
              ("Truth", "decode + validate"), ("WorkerReport", "build + encode"))
DC_MOTOR = str(report.ROOT / "examples" / "dc_motor" / "dc_motor.toml")
#: scenario, its name in the table, duration [s]
OTHERS = ((DC_MOTOR, "dc_motor", 5.0), ("remus-depth", "remus-depth", 60.0),
          ("heading-nonlinear", "heading-nonlinear", 60.0))


def lockstep(tree: Path, spec: str, duration: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="pac_bench_model_loop_") as out:
        result: dict[str, float] = baseline.side(tree, "lockstep", spec, str(duration), "0",
                                                 str(Path(out) / "run"))
    return result


def main() -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--baseline", default="main", metavar="REV",
                    help="the commit whose loop is 'before' (default: %(default)s)")
    args = ap.parse_args()
    passes = 1 if args.quick else 5
    load_start = report.load1()
    before, after = [], []
    codec_before: list[list[dict[str, Any]]] = []
    codec_after: list[list[dict[str, Any]]] = []
    with baseline.checkout(args.baseline) as tree:
        for _ in range(passes):
            before.append(lockstep(tree, "sim1", 60.0))
            after.append(lockstep(report.ROOT, "sim1", 60.0))
            codec_before.append(baseline.side(tree, "wire", str(CODEC_CALLS)))
            codec_after.append(baseline.side(report.ROOT, "wire", str(CODEC_CALLS)))
    others = [(name, lockstep(report.ROOT, spec, duration)) for spec, name, duration in OTHERS]
    load_end = report.load1()

    def rates(runs: list[dict[str, float]]) -> str:
        return ", ".join(f"{r['ticks_per_s']:.0f}" for r in runs)

    med_before = statistics.median(r["ticks_per_s"] for r in before)
    med_after = statistics.median(r["ticks_per_s"] for r in after)
    best_before = max(r["ticks_per_s"] for r in before)
    best_after = max(r["ticks_per_s"] for r in after)
    rows = [["sim1", "3", f"{baseline.describe(args.baseline)} (before)", "600", rates(before),
             f"{med_before:.0f}", str(sum(int(r["missed"]) for r in before)),
             f"{max(r['engine_diff'] for r in before):.1e}"],
            ["sim1", "3", "this tree (after)", "600", rates(after), f"{med_after:.0f}",
             str(sum(int(r["missed"]) for r in after)),
             f"{max(r['engine_diff'] for r in after):.1e}"]]
    rows += [[name, str(int(r["n"])), "this tree", str(int(r["ticks"])),
              f"{r['ticks_per_s']:.0f}", f"{r['ticks_per_s']:.0f}", str(int(r["missed"])),
              f"{r['engine_diff']:.1e}"] for name, r in others]
    table = report.table(["scenario", "n", "code", "ticks", "ticks/s of each run", "median",
                          "missed", "max |loop − engine|"], rows, align="lrlrrrrr")

    def best(passes_rows: list[list[dict[str, Any]]], message: str, step: str) -> float:
        return min(float(r["seconds"]) for rows_ in passes_rows for r in rows_
                   if r["message"] == message and r["step"] == step)

    def delta(message: str) -> float:
        step = "… with the scenario's bounds"
        return best(codec_after, message, step) - best(codec_before, message, step)

    per_tick_us = (8 * delta("WorkerReport") + 4 * delta("FusionControl")) * 1e6
    codec = report.table(
        ["message", "step", "before µs", "after µs"],
        [[m, st, f"{best(codec_before, m, st) * 1e6:.2f}", f"{best(codec_after, m, st) * 1e6:.2f}"]
         for m, st in CODEC_ROWS], align="llrr")
    info = report.machine_info()
    section = (
        f"{SECTION}\n\n"
        "Printed by `bench/bench_model_loop.py`: fault-free `pac run --lockstep` (2 fusion "
        "replicas, seed 0), the rate (S − 1) / (last − first `published_monotonic`) of the "
        "plant's record (startup excluded), sim1 alternately at the baseline commit and in "
        f"this tree ({passes} passes a side), then the other models' scenarios (which `pac "
        "run` refused before). The last column is the largest difference from the engine "
        "with the same seed in z, u, x_hat and the posterior.\n\n"
        f"Machine: {report.machine_line(info, ['eclipse-zenoh', 'msgspec', 'numpy'])}; load "
        f"average {load_start:.1f} at the start, {load_end:.1f} at the end (a shared 2-core "
        "machine: a run's rate moves by a factor of 2 with the other load, so compare the "
        "best runs and the per-message costs below).\n\n"
        f"{table}\n\n"
        "Per message, the codec of each side (`bench/side.py wire`, the best of the passes of "
        f"{CODEC_CALLS} calls in CPU time; the messages a service decodes every tick, with "
        "its scenario's bounds, which check the length of x and P against the model's "
        "n):\n\n"
        f"{codec}\n\n"
        f"sim1 after / before: {med_after / med_before:.2f} in the median ticks/s, "
        f"{best_after / best_before:.2f} in the best run's (the least disturbed by the other "
        "load). The paper's messages keep their shape (3-vectors, 3 × 3 covariances) and the "
        "services their written-out paths for n = 3; what the wire change adds per message is "
        "a length check of x and P against the model's n: a tick of sim1 (4 workers, 2 "
        "replicas) decodes 8 reports and 4 controls with bounds, "
        f"{per_tick_us:.1f} µs more CPU than before, against a tick period of "
        f"{1e6 / best_after:.0f} µs in the best run.\n")
    report.publish(section, args.out_dir or (None if args.quick else report.DOCS))


if __name__ == "__main__":
    main()
