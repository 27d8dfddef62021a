"""The loop at 10 Hz with a large bank: `pac run` in real time (speed 1) with a J x C grid
of `bench_bank.grid_scenario` (8 x 8 for 64 workers, 8 x 16 for 128), two fusion replicas, one
spare, the fusion deadline half a tick (50 ms) and the plant's 0.9 tick (90 ms).

Per size it prints the start-up (from `pac run`'s start to the plant's tick 0), the ticks the
plant missed (no control by its deadline), the fallbacks, the workers not fused in every tick,
and the percentiles of the latency from the plant's measurement z(k) to the control u(k) it
applies (the plant's own record, `latency_s`), the CPU each role spent per tick over the middle
80 % of the run (user + system, median over the role's processes; "all" is every process of the
run and `pac run`'s own, against the nproc x 100 ms a tick the machine has), with the load
average (1 min) at the start and at the end. Targets (docs/benchmarks.md, "10 Hz with 64 and
128 workers"): 64 workers for 10 min with 0 missed and p99 <= 20 ms, start-up <= 30 s; 128 for
2 min with 0 missed and p99 <= 50 ms, start-up <= 60 s; a worker process killed at 64, 0 missed.

``--run N:SECONDS:K`` hosts K hypotheses per worker process (``pac run
--hypotheses-per-worker``; without K: pac run's default for the bank and this machine), and
the line gives the worker processes' CPU per tick (median) and the bank's, per hypothesis (the
sum over the worker processes divided by N). ``--kill SECONDS`` SIGKILLs the first worker
process at that scenario time (its supervisor restarts it, or the spare takes over).

    .venv/bin/python bench/bench_realtime.py --run 64:600 --run 128:120
    .venv/bin/python bench/bench_realtime.py --run 64:180:1 --run 64:180:8 --run 128:120:16
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report
from bench_bank import grid_scenario
from bench_topology import ROLES, cpu, role_of

from pac.bus import free_tcp_port
from pac.deploy.run import DistributedRun, Fault, RunConfig, worker_groups
from pac.workers.service import process_name


def one(n: int, seconds: float, work: Path, per_worker: int | None = None,
        kill_at: float | None = None) -> str:
    """One real-time run of ``n`` workers for ``seconds`` of scenario time, ``per_worker``
    hypotheses per worker process, the first worker process killed at ``kill_at``; its line."""
    ticks = round(seconds * 10)
    sc = grid_scenario(n, ticks, work)
    cfg = RunConfig(scenario=sc, out=work / f"rt_{n}_{per_worker}", speed=1.0,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", startup_timeout=300.0,
                    hypotheses_per_worker=per_worker)
    kill = (None if kill_at is None else
            Fault(process_name(worker_groups(cfg)[0]), "kill", kill_at))
    load0, t0 = os.getloadavg()[0], time.monotonic()
    me = psutil.Process()
    lo, hi = ticks // 10, ticks - ticks // 10
    with DistributedRun(cfg) as dr:
        sup = dr.supervisor
        assert sup is not None
        dr.wait_tick(lo, timeout=600.0)
        pids = {name: pid for name in sup.names() if (pid := sup.pid(name)) is not None}
        c_a, self_a, k_a = cpu(pids), sum(me.cpu_times()[:2]), dr.tick
        if kill is not None:  # here, not in cfg.faults: DistributedRun.wait applies those
            dr.wait_tick(round(kill.at_s * 10), timeout=2 * seconds)
            dr.apply_fault(kill, dr.tick)
        dr.wait_tick(hi, timeout=2 * seconds)
        k_b, c_b, self_b = dr.tick, cpu(pids), sum(me.cpu_times()[:2])
        dr.wait(timeout=2 * seconds)
    sim = dr.result()
    load_end = os.getloadavg()[0]
    per: dict[str, list[float]] = {r: [] for r in ROLES}
    both = c_a.keys() & c_b.keys()
    for name in both:
        if (role := role_of(name)) is not None:
            per[role].append(1e3 * (c_b[name] - c_a[name]) / max(1, k_b - k_a))
    total = 1e3 * (sum(c_b[m] - c_a[m] for m in both) + self_b - self_a) / max(1, k_b - k_a)
    bank = 1e3 * sum(c_b[m] - c_a[m] for m in both if m.startswith("worker-")) / max(1, k_b - k_a)
    cpu_text = ", ".join(f"{r} {float(np.median(v)):.2f}" for r, v in per.items() if v)
    pm = np.asarray(sim["published_monotonic"])
    lat = np.asarray(sim["latency_s"], dtype=float)
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    loop = sim.summary["loop"]
    ids = sc.hypothesis_ids
    partial = [ids[i] for i in np.flatnonzero(~alive.all(axis=0))]
    short = np.flatnonzero(~alive.all(axis=1))  # ticks that fused without some hypothesis
    applied = lat[np.isfinite(lat)] * 1000.0
    latency = ("none applied" if not applied.size else " / ".join(
        f"{float(np.percentile(applied, p)):.1f}" for p in (50, 90, 99, 100)) + " ms")
    restarts = sum(v for k, v in loop.get("restarts", {}).items() if k.startswith("worker-"))
    killed = ""
    if kill is not None:  # the kill's tick, the ticks missed from it on, its hypotheses' return
        k_kill = loop["faults"][0]["tick"]
        gone = np.flatnonzero(~alive[k_kill:, :cfg.per_worker].all(axis=1))
        killed = (f"killed at tick {k_kill}, missed from there {int(sim['missed'][k_kill:].sum())}"
                  f", its hypotheses out {len(gone)} ticks, {restarts} restarts, ")
    return (f"{n} workers, {cfg.per_worker} per process ({len(worker_groups(cfg))} processes), "
            f"{ticks} ticks at 10 Hz: start-up {pm[0] - t0:.1f} s, "
            f"{killed}"
            f"missed {loop['missed_ticks']}, fallbacks {int(np.asarray(sim['fallback']).sum())}, "
            f"{len(partial)} workers not in every tick {partial[:4]} ({len(short)} ticks with "
            f"some left out, {int((~alive).sum())} left out in all: ticks "
            f"{short[:6].tolist()}), "
            f"z->u latency p50/p90/p99/max {latency}, "
            f"rate {(len(pm) - 1) / (pm[-1] - pm[0]):.2f} ticks/s; CPU ms/tick [{cpu_text}; "
            f"bank {bank / n:.3f} per hypothesis; all {total:.1f} of "
            f"{100 * (os.cpu_count() or 1)}]; "
            f"load average {load0:.1f} at the start, {load_end:.1f} at the end")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", default=[], metavar="N:SECONDS",
                    help="a run of N workers for SECONDS (default 64:600 and 128:120)")
    ap.add_argument("--keep", type=Path, help="keep the runs (logs) in this directory")
    ap.add_argument("--kill", type=float, metavar="SECONDS",
                    help="SIGKILL the first worker process at this scenario time")
    args = ap.parse_args(argv)
    runs = [tuple(int(x) for x in r.split(":")) for r in args.run or ["64:600", "128:120"]]
    print(f"nproc {report.machine_info()['nproc']}, load average {report.load1():.2f}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_realtime_") as tmp:
        work = args.keep or Path(tmp)
        for n, seconds, *k in runs:
            print(one(n, float(seconds), work, k[0] if k else None, args.kill), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
