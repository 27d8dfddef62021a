"""Each attack of docs/security.md once, against the run its test uses, and what it did.

    .venv/bin/python bench/bench_attacks.py                    # every case (~6-10 min)
    .venv/bin/python bench/bench_attacks.py --only flood       # cases whose name contains it
    .venv/bin/python bench/bench_attacks.py --list
    .venv/bin/python bench/bench_attacks.py --only "baseline lockstep"  # the shortest: one case

The attacks, the runs and the measurements are tests/attacks.py's (the same code as
tests/system/test_attacks.py); the ``baseline`` rows are the same runs without an attacker, on
the same machine, so that an effect of the machine's load is not taken for one of an attack. One
markdown table row per case, printed as it finishes:

attack | trajectory equal to the engine (lockstep: y/n, max |Δu|) | missed ticks | process
restarts (``summary["loop"]["restarts"]``) | peak RSS growth of the fusion processes [MB] |
run finished (y, n: exit code, or timeout) | wall s | notes (what else the case measures).

The engine is ``pac.engine.simulate.simulate(sc, mc=1, seed, compare=False)`` for the same seed.
Every process is started by ``pac.deploy.run.DistributedRun`` and ended by its supervisor (by pid);
the attacker's zenoh session is closed in any case. ``--json FILE`` also writes the details.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import report  # bench/ is on sys.path when run as a script

sys.path.insert(0, str(report.ROOT / "tests"))
import attacks  # tests/attacks.py

COLUMNS = ("#", "attack", "trajectory = engine (max |Δu|)", "missed ticks", "restarts",
           "fusion RSS growth [MB]", "finished", "wall [s]", "notes")


def trajectory_cell(o: attacks.Outcome) -> str:
    if o.sim is None:
        return "no record"
    du = o.engine_diff()["u"]
    du_s = "shape differs" if math.isinf(du) else f"{du:.2g}"
    if not o.lockstep:
        return f"n/a (real time; {du_s})"
    if not o.finished:
        return f"n ({du_s} over the {o.ticks} ticks run)"
    return f"{'y' if o.equals_engine() else 'n'} ({du_s})"


def missed_cell(o: attacks.Outcome, steps: int) -> str:
    if o.sim is None:
        return f"{o.plant_log_missed} (plant log)"
    if o.ticks < steps:
        return f"{o.missed} of {o.ticks} run"
    return str(o.missed)


def finished_cell(o: attacks.Outcome, steps: int) -> str:
    if o.error and o.sim is None and not o.finished:
        return f"error: {o.error}"
    if not o.finished:
        return f"timeout ({o.ticks}/{steps} ticks)"
    return "y" if o.exit_code == 0 else f"n (exit {o.exit_code})"


def row(entry: attacks.Entry, o: attacks.Outcome) -> str:
    """The case's markdown table row."""
    steps = round(entry.case.duration / 0.1)
    restarts = ", ".join(f"{n} {c}" for n, c in o.restarted.items()) or "none"
    rss = max(o.fusion_rss_growth_mb.values(), default=math.nan)
    note = entry.note(o) if entry.note is not None else ""
    if o.attack_errors:
        note = (note + "; " if note else "") + "attacker error: " + "; ".join(o.attack_errors)
    return report.table_row([
        str(entry.attack) if entry.attack else "–", entry.case.name, trajectory_cell(o),
        missed_cell(o, steps), restarts, f"{rss:+.1f}", finished_cell(o, steps),
        f"{o.wall_s:.0f}", note])


def details(o: attacks.Outcome) -> dict[str, Any]:
    """What ``--json`` writes of a case."""
    loop = {k: v for k, v in o.loop.items() if k not in ("faults",)}
    return {"case": o.case, "finished": o.finished, "exit_code": o.exit_code,
            "error": o.error, "wall_s": o.wall_s, "ticks": o.ticks, "missed": o.missed,
            "restarts": o.restarts, "rss_growth_mb": o.rss_growth_mb,
            "plant_log_growth_bytes": o.plant_log_growth_bytes,
            "engine_diff": o.engine_diff() if o.sim is not None else None,
            "stats": o.stats, "attack_errors": o.attack_errors, "loop": loop}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", action="append", default=[], metavar="TEXT",
                   help="run only the cases whose name contains TEXT (repeatable)")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline rows")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--out", type=Path, default=None,
                   help="keep each run's outputs under this directory (default: a tmp dir)")
    p.add_argument("--json", type=Path, default=None, help="write the details here too")
    args = p.parse_args(argv)
    entries = [e for e in attacks.CATALOG
               if (not args.only or any(s in e.case.name for s in args.only))
               and not (args.no_baseline and e.attack == 0)]
    if args.list:
        for e in entries:
            print(f"{e.attack}  {e.case.name}")
        return 0
    print(f"# pac attacks: {len(entries)} cases, load average {report.load1():.1f} at "
          f"start, {time.strftime('%Y-%m-%d %H:%M')}", flush=True)
    print(report.table_row(COLUMNS), report.table_rule(len(COLUMNS)), sep="\n", flush=True)
    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="pac-attacks-") as tmp:
        root = args.out if args.out is not None else Path(tmp)
        for i, e in enumerate(entries):
            o = attacks.run_case(e.case, root / f"case{i:02d}")
            print(row(e, o), flush=True)  # as each case finishes: a case takes up to a minute
            out.append(details(o))
    print(f"\nload average {report.load1():.1f} at the end", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
