"""CPU per tick per process of the lockstep loop, two source trees interleaved.

    .venv/bin/python bench/bench_cheap.py --baseline REV [--rounds 3] [--ticks 600]

``REV`` is the commit to compare against (default ``main``), checked out in a temporary
worktree (``baseline.checkout``). Each round runs the default loop (sim1's bank of 4, two
fusion replicas, lockstep, ``bench_loop.run_loop``) once per variant, in turn, so that the
machine's load falls on every variant alike:

- ``before``: the loop of ``REV``;
- ``after``: this tree, zenoh's own runtimes (``ZENOH_RUNTIME=()``, as ``pac run`` launches);
- ``after, one zenoh runtime``: this tree with :data:`ONE_RUNTIME` (every zenoh runtime handed
  over to one worker thread; measured, not adopted: docs/protocol.md §10).

Each case is a child process with the variant's tree first on ``PYTHONPATH``; it prints the
CPU each process spent per tick (``/proc/<pid>/task/*/stat`` between 20 % and 80 % of the
run: main thread, zenoh's runtime threads, other Python threads) as JSON. CPU time, not wall
time: the machine is shared. The table goes to stdout (Markdown), per role the median over
the rounds. Then the worker's filter step of each tree alone, CPU per call.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import baseline  # bench/ is on sys.path when run as a script

HERE = Path(__file__).resolve().parent
#: zenoh's runtimes (RON, the ``ZENOH_RUNTIME`` environment variable) all on one thread
ONE_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
               "rx: (handover: app), net: (handover: app))")
TREE = HERE.parent


def case_main(ticks: int) -> int:
    """One loop of ``ticks`` ticks; its CPU per tick per role as one JSON line."""
    import bench_loop  # bench/ is sys.path[0]

    import pac
    with tempfile.TemporaryDirectory() as tmp:
        r = bench_loop.run_loop(4, 2, ticks, Path(tmp))
    print(json.dumps({"pac": str(Path(pac.__file__).parent.parent), "rate": r.rate,
                      "missed": r.missed, "load1": r.load1, "cpu": r.cpu_per_tick}))
    return 0


def micro_main(n: int) -> int:
    """CPU per call, best of 5, as one JSON line: the worker's ``HypothesisFilter.step``
    (sim1, j2, ticks 0..n−1) and a replica's ``FusionCore.fuse`` of sim1's four workers'
    reports (their filters' own, ticks 0..n−1, every token up)."""
    import time

    from pac import wire
    from pac.core import scenario
    from pac.core.bank import hypothesis_sequences
    from pac.fusion.core import FusionCore
    from pac.workers.hypothesis import HypothesisFilter

    sc = scenario.load("sim1")
    seqs = hypothesis_sequences(sc)
    best = float("inf")
    for _ in range(5):
        f = HypothesisFilter(sc, sc.hypotheses[1], seqs[1])
        t0 = time.process_time()
        for k in range(n):
            f.step(k, 0.3 + 0.01 * k, 0.5, 10.0)
        best = min(best, (time.process_time() - t0) / n)

    def report(f: HypothesisFilter, k: int) -> wire.WorkerReport:
        o = f.step(k, 0.3 + 0.01 * k, 0.5, 10.0)
        return wire.WorkerReport(run="r", epoch=1, k=k, wid=f.hypothesis.id, theta=f.theta,
                                 loglik=o.loglik, u=o.u, x=o.x, P=o.P)

    filters = [HypothesisFilter(sc, h, s) for h, s in zip(sc.hypotheses, seqs, strict=True)]
    ticks = [{f.hypothesis.id: report(f, k) for f in filters} for k in range(n)]
    ids = set(sc.hypothesis_ids)
    fuse = float("inf")
    for _ in range(5):
        core = FusionCore(sc, "a", "r")
        t0 = time.process_time()
        for k, reports in enumerate(ticks):
            core.fuse(k, reports, present=ids)
        fuse = min(fuse, (time.process_time() - t0) / n)
    print(json.dumps({"step": best, "fuse": fuse}))
    return 0


def run_micro(tree: Path, n: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{HERE}"}
    out = subprocess.run([sys.executable, str(Path(__file__)), "--_micro", str(n)], env=env,
                         capture_output=True, text=True, timeout=600, check=True)
    got: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return got


def run_case(tree: Path, ticks: int, env_extra: dict[str, str]) -> dict[str, object]:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{HERE}", **env_extra}
    out = subprocess.run([sys.executable, str(Path(__file__)), "--_case", str(ticks)],
                         env=env, capture_output=True, text=True, timeout=900, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"case in {tree} failed ({out.returncode}):\n{out.stderr[-3000:]}")
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(str(result["pac"])).resolve() != tree.resolve():
        raise RuntimeError(f"case imported pac from {result['pac']}, not {tree}")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="main", metavar="REV",
                    help="the commit to compare against (default: %(default)s)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--_case", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_micro", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._case is not None:
        return case_main(args._case)
    if args._micro is not None:
        return micro_main(args._micro)
    with baseline.checkout(args.baseline) as before:
        return compare(before, args.rounds, args.ticks)


def compare(before: Path, rounds: int, ticks: int) -> int:
    """The table of the three variants over ``rounds`` rounds of ``ticks`` ticks, ``before``
    the baseline's tree; then the filter step of both trees."""
    variants = [("before", before, {"ZENOH_RUNTIME": "()"}),
                ("after", TREE, {"ZENOH_RUNTIME": "()"}),
                ("after, one zenoh runtime", TREE, {"ZENOH_RUNTIME": ONE_RUNTIME})]
    runs: dict[str, list[dict[str, object]]] = {name: [] for name, _, _ in variants}
    for i in range(rounds):
        for name, tree, env in variants:
            r = run_case(tree, ticks, env)
            runs[name].append(r)
            print(f"round {i + 1} {name}: {json.dumps(r)}", file=sys.stderr, flush=True)
    print(f"CPU per tick per process, median of {rounds} rounds of {ticks} lockstep "
          "ticks (sim1, 4 workers, 2 fusion replicas); main thread / zenoh's threads / "
          "other Python threads\n")
    print("| variant | ticks/s | plant | worker | fusion | load1 |")
    print("|---|---|---|---|---|---|")
    for name, _, _ in variants:
        cells = []
        for role in ("plant", "worker", "fusion"):
            parts = {k: statistics.median(float(r["cpu"][role][k]) for r in runs[name])  # type: ignore[index]
                     for k in ("main", "zenoh", "pythreads")}
            total = sum(parts.values())
            cells.append(f"{total * 1e6:.0f} µs ({parts['main'] * 1e6:.0f} / "
                         f"{parts['zenoh'] * 1e6:.0f} / {parts['pythreads'] * 1e6:.0f})")
        rate = statistics.median(float(r["rate"]) for r in runs[name])  # type: ignore[arg-type]
        load = statistics.median(float(r["load1"]) for r in runs[name])  # type: ignore[arg-type]
        print(f"| {name} | {rate:.0f} | {' | '.join(cells)} | {load:.1f} |")
    micro: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    for _ in range(rounds):
        for name, tree in (("before", before), ("after", TREE)):
            micro[name].append(run_micro(tree, 3000))
    for what, label in (("step", "The worker's filter step (`HypothesisFilter.step`, sim1's j2"),
                        ("fuse", "A replica's fusion (`FusionCore.fuse`, sim1's 4 reports")):
        best_before, best_after = (min(m[what] for m in micro[v]) for v in ("before", "after"))
        print(f"\n{label}, 3000 ticks), CPU per call, best of {rounds} × 5: before "
              f"{best_before * 1e6:.1f} µs, after {best_after * 1e6:.1f} µs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
