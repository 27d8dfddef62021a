"""What naming the channels after the model (docs/foxglove.md, "Another model") costs an
observer: CPU per tick of ``LoopChannels``, the work of ``pac record`` and ``pac foxglove``
on every sample, for sim1 at a baseline commit (default ``main``) and in the working tree,
alternating, and for the other models' scenarios in the working tree.

    .venv/bin/python bench/bench_channels.py                  # 5 passes a side, writes docs
    .venv/bin/python bench/bench_channels.py --quick          # 1 pass, prints only
    .venv/bin/python bench/bench_channels.py --baseline REV   # before = the channels at REV

Each measurement is ``bench/side.py channels``: a synthetic lockstep loop of the scenario's
sizes (a measurement, the truth, a report per hypothesis, two replicas' controls per tick)
fed to one tree's ``LoopChannels`` in a fresh interpreter, the best of its 3 passes in CPU
time. Writes the section "## Models: the observers' channels" of docs/benchmarks.md.
"""

from __future__ import annotations

import baseline  # bench/ is on sys.path when run as a script
import report

SECTION = "## Models: the observers' channels"
TICKS = 2000
DC_MOTOR = str(report.ROOT / "examples" / "dc_motor" / "dc_motor.toml")
#: scenario, its name in the table
OTHERS = ((DC_MOTOR, "dc_motor"), ("remus-depth", "remus-depth"))


def main() -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--baseline", default="main", metavar="REV",
                    help="the commit whose channels are 'before' (default: %(default)s)")
    args = ap.parse_args()
    passes = 1 if args.quick else 5
    load_start = report.load1()
    before, after = [], []
    with baseline.checkout(args.baseline) as tree:
        for _ in range(passes):
            before.append(baseline.side(tree, "channels", "sim1", str(TICKS)))
            after.append(baseline.side(report.ROOT, "channels", "sim1", str(TICKS)))
    others = [(name, baseline.side(report.ROOT, "channels", spec, str(TICKS)))
              for spec, name in OTHERS]
    load_end = report.load1()
    b = min(r["seconds_per_tick"] for r in before)
    a = min(r["seconds_per_tick"] for r in after)
    rows = [["sim1", f"{baseline.describe(args.baseline)} (before)",
             f"{before[0]['samples_per_tick']:.0f}", f"{b * 1e6:.0f}"],
            ["sim1", "this tree (after)", f"{after[0]['samples_per_tick']:.0f}",
             f"{a * 1e6:.0f}"]]
    rows += [[name, "this tree", f"{r['samples_per_tick']:.0f}",
              f"{r['seconds_per_tick'] * 1e6:.0f}"] for name, r in others]
    table = report.table(["scenario", "code", "samples per tick", "µs CPU per tick"], rows,
                         align="llrr")
    info = report.machine_info()
    section = (
        f"{SECTION}\n\n"
        "Printed by `bench/bench_channels.py`: CPU per tick of `LoopChannels` (what `pac "
        "record` and `pac foxglove` do with every sample) over a synthetic lockstep loop of "
        f"{TICKS} ticks of each scenario's sizes, the best of {passes} passes a side of 3 "
        "each, sim1 alternately at the baseline commit and in this tree, then the other "
        "models in this tree (told their model).\n\n"
        f"Machine: {report.machine_line(info, ['msgspec'])}; load average {load_start:.1f} at "
        f"the start, {load_end:.1f} at the end.\n\n"
        f"{table}\n\n"
        f"sim1 after / before: {a / b:.2f}. Per tick the channels now also derive the state "
        "by name from the truth and the first control (`/pac/state/truth`, "
        "`/pac/state/estimate`) and θ from the truth (`/pac/theta/truth`); the loop's own "
        "processes do not change.\n")
    report.publish(section, args.out_dir or (None if args.quick else report.DOCS))


if __name__ == "__main__":
    main()
