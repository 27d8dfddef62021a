"""The test suite's tiers, timed: each pytest command of a Makefile target, run as the target
runs it, with its wall time, its CPU time (its own and its children's), its outcome line, the
tests that failed and the load average before and after.

    .venv/bin/python bench/bench_suite.py test-fast          # the edit-test loop
    .venv/bin/python bench/bench_suite.py test --fresh       # every tier, as from a fresh clone
    .venv/bin/python bench/bench_suite.py test --skip "-m netns" --durations 20
    .venv/bin/python bench/bench_suite.py test SYSTEM_WORKERS=2 --skip "-m netns"

The commands are the target's own (``make -n``, the venv's stamp taken as made, ``BIN`` the
directory of this interpreter), so the bench times what ``make`` runs, minus lint and the
venv; like the Makefile it lets Python write bytecode. ``--fresh`` first removes the
``__pycache__`` folders of the repository (a fresh clone has none). ``VAR=VALUE`` arguments go
to make (``SYSTEM_WORKERS=2``). ``--skip WORD`` leaves out the commands that contain WORD (the
netns tier needs root). ``--durations N`` passes
``--durations=N`` to pytest and prints its slowest tests. One markdown table on stdout; the
"Test suite" section of docs/benchmarks.md quotes it.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import report  # bench/ is on sys.path when run as a script

COLUMNS = ("command", "outcome", "wall [s]", "CPU [s]", "load before", "load after")


def target_commands(target: str, variables: list[str]) -> list[list[str]]:
    """The pytest command lines ``make TARGET VARIABLES`` runs, with this interpreter's venv as
    BIN."""
    out = subprocess.run(["make", "-n", "-o", ".venv/.installed", target, *variables,
                          f"BIN={Path(sys.executable).parent}"], cwd=report.ROOT, check=True,
                         capture_output=True, text=True).stdout
    return [shlex.split(line) for line in out.splitlines() if " -m pytest " in line]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def outcome(text: str) -> str:
    """pytest's last summary line ("1519 passed, 34 deselected in 35.1s"), without the time."""
    lines = [ln.strip("= ") for ln in text.splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    return re.sub(r" in [\d.]+s.*", "", lines[-1]) if lines else "no summary"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("target", choices=("test-fast", "test"), help="the Makefile target")
    p.add_argument("variables", nargs="*", metavar="VAR=VALUE",
                   help="make variables (SYSTEM_WORKERS=2)")
    p.add_argument("--fresh", action="store_true", help="remove every __pycache__ first")
    p.add_argument("--skip", action="append", default=[], metavar="WORD",
                   help="leave out the commands containing WORD (repeatable)")
    p.add_argument("--durations", type=int, default=0, metavar="N",
                   help="print each command's N slowest tests")
    args = p.parse_args(argv)
    if args.fresh:
        for cache in report.ROOT.rglob("__pycache__"):
            if ".venv" not in cache.parts:
                shutil.rmtree(cache)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    commands = [c for c in target_commands(args.target, args.variables)
                if not any(w in " ".join(c) for w in args.skip)]
    print(f"# make {args.target}{' from a fresh clone' if args.fresh else ''}: "
          f"{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores", flush=True)
    rows, slowest = [], []
    total_wall = total_cpu = 0.0
    for cmd in commands:
        if args.durations:
            cmd = [*cmd, f"--durations={args.durations}"]
        load0, cpu0, t0 = report.load1(), children_cpu(), time.monotonic()
        proc = subprocess.run(cmd, cwd=report.ROOT, env=env, capture_output=True, text=True,
                              check=False)
        wall, cpu = time.monotonic() - t0, children_cpu() - cpu0
        total_wall, total_cpu = total_wall + wall, total_cpu + cpu
        shown = " ".join(cmd[cmd.index("pytest") + 1:])
        rows.append([f"`pytest {shown}`", outcome(proc.stdout), f"{wall:.0f}", f"{cpu:.0f}",
                     f"{load0:.1f}", f"{report.load1():.1f}"])
        print(report.table_row(rows[-1]), flush=True)
        for line in proc.stdout.splitlines():
            if line.startswith(("FAILED", "ERROR")):
                print(f"  {line}", flush=True)
        if args.durations:
            slowest.append((shown, [ln for ln in proc.stdout.splitlines()
                                    if re.match(r"\d+\.\d+s (call|setup|teardown)", ln)]))
    rows.append(["total", "", f"{total_wall:.0f}", f"{total_cpu:.0f}", "", ""])
    print("\n" + report.table(COLUMNS, rows, align="llrrrr"))
    for shown, lines in slowest:
        print(f"\n`pytest {shown}`, slowest:\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
