"""The test suite's tiers, timed: each pytest command of a Makefile target, run as the target
runs it, with its wall time, its CPU time (its own and its children's), its outcome line, the
tests that failed and the load average before and after.

    .venv/bin/python bench/bench_suite.py test-fast          # the edit-test loop
    .venv/bin/python bench/bench_suite.py test --fresh       # every tier, as from a fresh clone
    .venv/bin/python bench/bench_suite.py test --skip "-m netns" --durations 20
    .venv/bin/python bench/bench_suite.py test SYSTEM_WORKERS=0 --skip "-m netns"  # one at a time

The commands are the target's own (``make -n``, the venv's stamp taken as made, ``BIN`` the
directory of this interpreter), so the bench times what ``make`` runs, minus lint and the
venv; like the Makefile it lets Python write bytecode. ``--fresh`` first removes the
``__pycache__`` folders of the repository (a fresh clone has none). ``VAR=VALUE`` arguments go
to make (``SYSTEM_WORKERS=0``). ``--skip WORD`` leaves out the commands that contain WORD (the
netns tier needs root). ``--durations N`` passes
``--durations=N`` to pytest and prints its slowest tests. ``--cpu`` loads the plugin
``bench/cpu_probe.py`` and prints, per pytest process, its session's CPU time, its tests' and
the difference (collection and start-up), and the N tests (``--durations``, default 10) of
most CPU. One markdown table on stdout; the "Test suite" section of docs/benchmarks.md quotes
it.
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
import tempfile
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
                   help="make variables (SYSTEM_WORKERS=0)")
    p.add_argument("--fresh", action="store_true", help="remove every __pycache__ first")
    p.add_argument("--skip", action="append", default=[], metavar="WORD",
                   help="leave out the commands containing WORD (repeatable)")
    p.add_argument("--durations", type=int, default=0, metavar="N",
                   help="print each command's N slowest tests")
    p.add_argument("--cpu", action="store_true",
                   help="CPU per pytest process and per test (bench/cpu_probe.py)")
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
    rows, slowest, probes = [], [], []
    total_wall = total_cpu = 0.0
    for cmd in commands:
        if args.durations:
            cmd = [*cmd, f"--durations={args.durations}"]
        probe = Path(tempfile.mkdtemp(prefix="pac_cpu_probe_")) if args.cpu else None
        run_env = env if probe is None else env | {
            "PAC_CPU_PROBE_DIR": str(probe),
            "PYTHONPATH": os.pathsep.join(filter(None, [str(report.BENCH),
                                                        env.get("PYTHONPATH")]))}
        if probe is not None:
            cmd = [*cmd, "-p", "cpu_probe"]
        load0, cpu0, t0 = report.load1(), children_cpu(), time.monotonic()
        proc = subprocess.run(cmd, cwd=report.ROOT, env=run_env, capture_output=True,
                              text=True, check=False)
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
        if probe is not None:
            probes.append((shown, probe_text(probe, args.durations or 10)))
            shutil.rmtree(probe, ignore_errors=True)
    rows.append(["total", "", f"{total_wall:.0f}", f"{total_cpu:.0f}", "", ""])
    print("\n" + report.table(COLUMNS, rows, align="llrrrr"))
    for shown, lines in slowest:
        print(f"\n`pytest {shown}`, slowest:\n" + "\n".join(lines))
    for shown, text in probes:
        print(f"\n`pytest {shown}`, CPU:\n{text}")
    return 0


def probe_text(probe: Path, most: int) -> str:
    """The files bench/cpu_probe.py wrote: a table of each pytest process (session, tests,
    the rest), then the ``most`` tests of most CPU."""
    rows, tests = [], []
    for path in sorted(probe.glob("*.txt")):
        lines = [ln.split(" ", 2) for ln in path.read_text().splitlines()]
        session = [float(p[0]) for p in lines if p[-1] == "session"]
        mine = [(float(p[0]), float(p[1]), p[2]) for p in lines if len(p) == 3]
        tests += mine
        own = sum(c for c, _, _ in mine)
        total = session[0] if session else float("nan")
        rows.append([path.stem, str(len(mine)), f"{total:.1f}", f"{own:.1f}",
                     f"{total - own:.1f}"])
    table = report.table(["process", "tests", "session CPU [s]", "tests CPU [s]",
                          "rest [s]"], rows, align="lrrrr")
    top = sorted(tests, reverse=True)[:most]
    note = ("(a process without tests is xdist's controller: its session's CPU includes its "
            "workers')")
    return table + "\n" + note + "\n\n" + "\n".join(f"{c:.2f} s CPU, {w:.2f} s wall  {n}"
                                       for c, w, n in top)


if __name__ == "__main__":
    sys.exit(main())
