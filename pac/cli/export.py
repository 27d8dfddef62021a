"""Write a run directory's data as two tidy tables, for pandas, R, a spreadsheet or a database.
RUN_DIR holds runs.npz and summary.json (docs/architecture.md §6), written by `pac simulate`
or `pac run`:

  posterior.csv | .parquet  one row per (run, tick, hypothesis): run, k, t, hypothesis, J, C,
                            posterior (and alive, for a distributed run)
  ticks.csv | .parquet      one row per (run, tick): run, k, t, z, u, u_desired, heading_true,
                            heading_estimate, heading_command, J_true (and missed, fallback,
                            latency_s, for a distributed run)

Units: t in s, z and headings in deg, u in V, J in lb·ft², C in lb·ft²/s (another model's
in its units, u in its control_unit). Needs pandas, and
pyarrow for parquet: pip install 'pac[dataframes]'.

examples:
  pac simulate sim1 --mc 100 --out out/sim1 && pac export out/sim1
  pac export out/run2 --format parquet --out out/tables
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from pac import files
from pac.cli.args import CliError

FORMATS = ("csv", "parquet")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="RUN_DIR", help="run directory holding runs.npz and summary.json")
    p.add_argument("--format", choices=FORMATS, default="csv", help="file format (default csv)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="where to write the two files, created if needed (default: RUN_DIR)")


def run(args: argparse.Namespace) -> int:
    from pac.engine import frames

    needed = ["pandas", "pyarrow"] if args.format == "parquet" else ["pandas"]
    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise CliError(f"{args.format} export needs {' and '.join(missing)}: {frames.EXTRA}")
    from pac.engine.result import load

    sim = load(args.dir)
    out = Path(args.out if args.out is not None else args.dir)
    files.check_writable(out)
    for name, frame in (("posterior", sim.to_dataframe()), ("ticks", sim.ticks_dataframe())):
        path = out / f"{name}.{args.format}"
        with files.replacing(path) as tmp:
            if args.format == "csv":
                frame.to_csv(tmp, index=False)
            else:
                frame.to_parquet(tmp, index=False)
        print(f"{path}: {len(frame)} rows x {len(frame.columns)} columns")
    return 0
