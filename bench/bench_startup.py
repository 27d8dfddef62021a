"""Start-up cost of a bank's offline sequences, before and after, on the same machine.

    .venv/bin/python bench/bench_startup.py                   # writes "## Start-up: offline
                                                              #   sequences that converge"
    .venv/bin/python bench/bench_startup.py --quick           # 4 and 64 hypotheses, prints only
    .venv/bin/python bench/bench_startup.py --baseline REV    # "before" at REV (default main)
    .venv/bin/python bench/bench_startup.py --repeats 1       # best of 1 instead of 3

For banks of 4, 64 and 128 hypotheses (``bench_bank.grid_scenario``) over 600 and 6000 ticks:
the CPU of a fusion replica's ``ReportCheck`` (every hypothesis's offline sequences), of one
worker's own sequences and filter, and of a replica's first tick (the bank's reports of tick
0 checked). Each side runs in a fresh interpreter with that tree's ``pac``
(``baseline.side``: ``bench/side.py startup``), the two sides alternating case by case. The
section's text is ``bench/templates/startup.md``.
"""

from __future__ import annotations

import sys

import baseline  # bench/ is on sys.path when run as a script
import report

CASES = ((4, 600), (4, 6000), (64, 600), (64, 6000), (128, 600), (128, 6000))
QUICK = ((4, 600), (64, 6000))


def measure(rev: str, cases: tuple[tuple[int, int], ...], repeats: int
            ) -> list[tuple[int, int, dict[str, float], dict[str, float]]]:
    rows = []
    with baseline.checkout(rev) as tree:
        for n, ticks in cases:
            args = ("startup", str(n), str(ticks), str(repeats))
            before = baseline.side(tree, *args)
            after = baseline.side(report.ROOT, *args)
            rows.append((n, ticks, before, after))
            print(f"{n} x {ticks}: before {before}, after {after}", file=sys.stderr)
    return rows


def render(rows: list[tuple[int, int, dict[str, float], dict[str, float]]], rev: str,
           repeats: int, info: dict[str, str], load: tuple[float, float]) -> str:
    def cell(b: float, a: float, unit: float = 1.0, digits: int = 3) -> str:
        return f"{b * unit:.{digits}f} → {a * unit:.{digits}f}"

    table = report.table(
        ["hypotheses × ticks", "ReportCheck [s]", "one worker's sequences [s]",
         "first tick's checks [ms]", "ReportCheck × faster"],
        [[f"{n} × {ticks}", cell(b["check_s"], a["check_s"]),
          cell(b["worker_s"], a["worker_s"]),
          cell(b["first_tick_s"], a["first_tick_s"], 1e3, 2),
          f"{report.ratio(b['check_s'], a['check_s']):.0f}"]
         for n, ticks, b, a in rows], align="lllll")
    return report.render_template(
        "startup.md", rev=baseline.describe(rev), repeats=repeats,
        machine=report.machine_line(info, ["numpy"]), table=table,
        load=f"{load[0]:.1f} at the start, {load[1]:.1f} at the end")


def main(argv: list[str] | None = None) -> int:
    ap = report.parser(__doc__)
    ap.add_argument("--baseline", default="main", help="the commit of 'before' (default main)")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many (default 3)")
    args = ap.parse_args(argv)
    cases, repeats = (QUICK, 1) if args.quick else (CASES, args.repeats)
    start = report.load1()
    rows = measure(args.baseline, cases, repeats)
    text = render(rows, args.baseline, repeats, report.machine_info(), (start, report.load1()))
    report.publish(text, args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
