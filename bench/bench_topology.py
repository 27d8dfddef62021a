"""The loop's topology against the bank's size: links per process, start-up to the first tick,
lockstep ticks/s and CPU per tick per role, for this tree and a baseline commit, alternated.

    .venv/bin/python bench/bench_topology.py                        # N = 4, 16, 32, 64
    .venv/bin/python bench/bench_topology.py --sizes 64,128 --baseline-sizes 64
    .venv/bin/python bench/bench_topology.py --baseline ''          # this tree only

Each measurement is one lockstep ``pac.deploy.run.DistributedRun`` (two fusion replicas, one
spare, a J × C grid of ``bench_bank.grid_scenario``) on a fresh port, run by ``--side`` in a
fresh interpreter with the measured tree first on ``sys.path`` (``bench/baseline.py``), so that
the baseline runs its own ``pac``. Per run:

- start-up: from entering the run to the plant's tick 0 (``published_monotonic[0]``);
- links: the ESTABLISHED TCP connections of each process at the window's end, by role
  (median over the role's processes);
- CPU per tick: user + system time of each process over the ticks of the window (between two
  samples, the ticks the plant published in between), by role (median), and of all the run's
  processes together (the ``pac run`` process itself, which holds the hub, included);
- ticks/s: lockstep, over the same window, from the plant record;
- silent: workers in no fused tick's alive set.

A baseline that does not reach tick 0 within ``--startup`` seconds is printed as such. Every
process is ended by pid (the run's supervisor); every port comes from ``free_tcp_port``. It
prints its results only; docs/benchmarks.md, "Topology: links linear in the bank", is written
from them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import baseline
import numpy as np
import psutil
import report  # bench/ is on sys.path when run as a script
from bench_bank import grid_scenario

ROLES = ("plant", "worker", "fusion", "router")


def role_of(name: str) -> str | None:
    for role in ROLES:
        if name == role or name.startswith(f"{role}-"):
            return role
    return "worker" if name.startswith("spare-") else None


def cpu(pids: dict[str, int]) -> dict[str, float]:
    """Per process name: CPU seconds so far (user + system)."""
    out = {}
    for name, pid in pids.items():
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.Error:
            continue
        out[name] = t.user + t.system
    return out


def links(pids: dict[str, int]) -> dict[str, int]:
    """Per process name: its ESTABLISHED TCP connections (slow: reads the host's socket
    table per process, so it is sampled outside the CPU window)."""
    out = {}
    for name, pid in pids.items():
        try:
            conns = psutil.Process(pid).net_connections(kind="tcp")
        except psutil.Error:
            continue
        out[name] = sum(1 for c in conns if c.status == psutil.CONN_ESTABLISHED)
    return out


def side(n: int, ticks: int, window: tuple[int, int], startup: float) -> dict[str, Any]:
    """One run of ``n`` workers with this interpreter's ``pac`` (the measured tree's)."""
    from pac.bus import free_tcp_port
    from pac.deploy.run import DistributedRun, RunConfig

    with tempfile.TemporaryDirectory(prefix="bench_topology_") as tmp:
        sc = grid_scenario(n, ticks, Path(tmp))
        # one process per hypothesis, the layout whose links this compares (a baseline from
        # before the setting has no other)
        one_each = ({"hypotheses_per_worker": 1}
                    if "hypotheses_per_worker" in RunConfig.__dataclass_fields__ else {})
        cfg = RunConfig(scenario=sc, out=Path(tmp) / "run", speed=None,
                        endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", startup_timeout=startup,
                        **one_each)  # type: ignore[arg-type]
        t0 = time.monotonic()
        me = psutil.Process()
        with DistributedRun(cfg) as dr:
            sup = dr.supervisor
            assert sup is not None
            if not dr.wait_tick(window[0], timeout=startup + 60.0):
                return {"n": n, "started": False, "startup_s": startup}
            pids = {name: pid for name in sup.names() if (pid := sup.pid(name)) is not None}
            c_a, self_a, k_a = cpu(pids), sum(me.cpu_times()[:2]), dr.tick
            dr.wait_tick(window[1], timeout=600.0)
            k_b, c_b, self_b = dr.tick, cpu(pids), sum(me.cpu_times()[:2])
            n_links = links(pids)
            code = dr.wait(timeout=600.0)
        sim = dr.result()
    pm = np.asarray(sim["published_monotonic"])
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    per: dict[str, list[float]] = {r: [] for r in ROLES}
    by_role: dict[str, list[int]] = {r: [] for r in ROLES}
    for name in c_a.keys() & c_b.keys():
        role = role_of(name)
        if role is not None:
            per[role].append((c_b[name] - c_a[name]) / max(1, k_b - k_a))
    for name, count in n_links.items():
        role = role_of(name)
        if role is not None:
            by_role[role].append(count)
    total = (sum(c_b[m] - c_a[m] for m in c_a.keys() & c_b.keys())
             + self_b - self_a) / max(1, k_b - k_a)
    lo, hi = window
    return {"n": n, "started": True, "exit": code, "startup_s": float(pm[0] - t0),
            "rate": float((hi - lo) / (pm[hi] - pm[lo])),
            "links": {r: float(np.median(v)) for r, v in by_role.items() if v},
            "cpu_ms": {r: 1e3 * float(np.median(v)) for r, v in per.items() if v},
            "cpu_total_ms": 1e3 * total,
            "silent": int((~alive.any(axis=0)).sum()),
            "missed": int(sim.summary["loop"]["missed_ticks"])}


def line(tag: str, r: dict[str, Any]) -> str:
    if not r["started"]:
        return f"  {tag:>9} N={r['n']:>3}: no tick 0 within {r['startup_s']:.0f} s"
    links = ", ".join(f"{k} {v:g}" for k, v in r["links"].items())
    cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_ms"].items())
    return (f"  {tag:>9} N={r['n']:>3}: start {r['startup_s']:5.1f} s, {r['rate']:6.1f} ticks/s, "
            f"links [{links}], CPU ms/tick [{cpu}; all {r['cpu_total_ms']:.1f}], "
            f"silent {r['silent']}, missed {r['missed']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ints = lambda s: [int(x) for x in s.split(",") if x]  # noqa: E731
    ap.add_argument("--sizes", type=ints, default=[4, 16, 32, 64])
    ap.add_argument("--baseline", default="3f546a3",
                    help="the commit to compare with ('' for none; default: the full mesh)")
    ap.add_argument("--baseline-sizes", type=ints, default=None,
                    help="sizes the baseline runs (default --sizes)")
    ap.add_argument("--ticks", type=int, default=400)
    ap.add_argument("--window", type=ints, default=[50, 350])
    ap.add_argument("--startup", type=float, default=120.0, help="bound on tick 0 [s]")
    ap.add_argument("--side", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    window = (args.window[0], args.window[1])
    if args.side is not None:
        print(json.dumps(side(args.side, args.ticks, window, args.startup)))
        return 0
    print(f"nproc {report.machine_info()['nproc']}, load average {report.load1():.2f}",
          flush=True)
    here = report.ROOT
    script = Path(__file__).resolve()
    common = ["--ticks", str(args.ticks), "--window", f"{window[0]},{window[1]}",
              "--startup", str(args.startup)]

    def measure(tree: Path, n: int) -> dict[str, Any]:
        env = os.environ | {"PYTHONPATH": f"{tree}{os.pathsep}{script.parent}"}
        import subprocess
        out = subprocess.run([sys.executable, str(script), "--side", str(n), *common],
                             env=env, cwd=tree, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"--side {n} in {tree} failed:\n{out.stderr[-3000:]}")
        result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
        return result

    base_sizes = args.baseline_sizes if args.baseline_sizes is not None else args.sizes
    if args.baseline:
        with baseline.checkout(args.baseline) as tree:
            tag = baseline.describe(args.baseline)
            for n in args.sizes:
                print(line("this", measure(here, n)), flush=True)
                if n in base_sizes:
                    print(line(tag, measure(tree, n)), flush=True)
    else:
        for n in args.sizes:
            print(line("this", measure(here, n)), flush=True)
    print(f"load average {report.load1():.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
