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
sum over the worker processes divided by N). ``--kill ROLE:SECONDS`` SIGKILLs one process at
that scenario time: ``worker`` the first worker process (the spare takes over, the supervisor
restarts the dead one as the new spare), ``fusion`` the replica whose control came first at the
last tick (the one the plant applies; the standby's controls carry on, the supervisor restarts
it), ``router`` the ``pac router`` that holds the endpoint (the run gets ``--router``: the hub of
a plain ``pac run`` is the ``pac run`` process itself). The line adds the ticks missed around
the kill, which replica was applied before and after it, and when the killed process was back:
its new pid; for a replica its first control again, for the router the first tick a client of
the endpoint saw again, for a worker process its hypotheses' ticks out of the applied control.

    .venv/bin/python bench/bench_realtime.py --run 64:600 --run 128:120
    .venv/bin/python bench/bench_realtime.py --run 64:180:1 --run 64:180:8 --run 128:120:16
    .venv/bin/python bench/bench_realtime.py --run 64:120:8 --kill fusion:60

``--figure PNG`` plots the runs' p50 and p99 latency and the whole loop's CPU a tick against N,
one line per grouping (docs/figures/realtime_grouping.png).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report
from bench_bank import grid_scenario
from bench_topology import ROLES, cpu, role_of

from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port
from pac.deploy.run import DistributedRun, Fault, RunConfig, worker_groups
from pac.engine.result import Simulation
from pac.workers.service import process_name

KILL_ROLES = ("worker", "fusion", "router")
#: The p99 targets at 10 Hz (docs/benchmarks.md, "10 Hz with 64 and 128 workers") [ms]
TARGET_P99_MS = {16: 5.0, 64: 20.0, 128: 50.0}
AROUND_S = 5.0  # the kill's window: missed ticks this long before and after it


@dataclass(frozen=True)
class Kill:
    """``--kill ROLE:SECONDS``: which role's process to SIGKILL, at what scenario time."""

    role: str
    at_s: float

    @classmethod
    def parse(cls, text: str) -> Kill:
        role, _, at = text.rpartition(":")
        if role not in KILL_ROLES:
            raise argparse.ArgumentTypeError(
                f"--kill {text!r}: ROLE:SECONDS with ROLE one of {', '.join(KILL_ROLES)}")
        return cls(role, float(at))


@dataclass
class Seen:
    """What the bench's sessions saw, on zenoh's threads (bookkeeping only): per tick the
    replica whose control came first, per replica the wall time of each tick's control, and
    the wall time of every progress sample a client of the endpoint received."""

    run_id: str
    first: dict[int, str] = field(default_factory=dict)
    controls: dict[str, dict[int, float]] = field(default_factory=dict)
    progress: list[tuple[int, float]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_control(self, _key: str, payload: bytes) -> None:
        c = wire.try_decode(wire.decode_fusion_control, payload, None, run=self.run_id)
        if c is not None:
            with self.lock:
                self.first.setdefault(c.k, c.fid)
                self.controls.setdefault(c.fid, {}).setdefault(c.k, time.monotonic())

    def on_progress(self, _key: str, payload: bytes) -> None:
        m = wire.try_decode(wire.decode_measurement, payload, None, run=self.run_id)
        if m is not None:
            with self.lock:
                self.progress.append((m.k, time.monotonic()))

    def applied_last(self) -> str:
        with self.lock:
            return self.first[max(self.first)]


@dataclass(frozen=True)
class Row:
    """What the figure shows of one run: the bank, its worker processes, the latency
    percentiles [ms] and the whole run's CPU a tick [ms]."""

    n: int
    processes: int
    p50_ms: float
    p99_ms: float
    cpu_all_ms: float


def one(n: int, seconds: float, work: Path, per_worker: int | None = None,
        kill: Kill | None = None) -> tuple[str, Row]:
    """One real-time run of ``n`` workers for ``seconds`` of scenario time, ``per_worker``
    hypotheses per worker process, one process SIGKILLed as ``kill`` says; its line and its
    row of the figure."""
    ticks = round(seconds * 10)
    sc = grid_scenario(n, ticks, work)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = RunConfig(scenario=sc, out=work / f"rt_{n}_{per_worker}", speed=1.0,
                    endpoint=endpoint, startup_timeout=300.0, hypotheses_per_worker=per_worker,
                    router=kill is not None and kill.role == "router")
    seen = Seen(cfg.run_id)
    load0, t0 = os.getloadavg()[0], time.monotonic()
    me = psutil.Process()
    lo, hi = ticks // 10, ticks - ticks // 10
    fault, back = None, None
    with DistributedRun(cfg) as dr:
        sup = dr.supervisor
        assert sup is not None and dr.bus is not None
        dr.bus.subscribe(wire.fusion_controls_expr(cfg.vehicle), seen.on_control)
        dr.wait_tick(lo, timeout=600.0)
        pids = {name: pid for name in sup.names() if (pid := sup.pid(name)) is not None}
        c_a, self_a, k_a = cpu(pids), sum(me.cpu_times()[:2]), dr.tick
        with contextlib.ExitStack() as stack:
            if cfg.router:  # the endpoint's view, as outsiders have it
                client = stack.enter_context(ZenohBus(client_config(endpoint)))
                client.subscribe(wire.progress_key(cfg.vehicle), seen.on_progress)
            if kill is not None:  # here, not in cfg.faults: DistributedRun.wait applies those
                dr.wait_tick(round(kill.at_s * 10), timeout=2 * seconds)
                target = {"worker": process_name(worker_groups(cfg)[0]), "router": "router",
                          "fusion": f"fusion-{seen.applied_last()}"}[kill.role]
                fault = Fault(target, "kill", kill.at_s)
                old = sup.pid(target)
                dr.apply_fault(fault, dr.tick)
                back = new_pid(dr, target, old, timeout=30.0)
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
    killed = "" if fault is None else killed_text(sim, fault, back, seen, cfg.per_worker) + ", "
    nan = float("nan")
    row = Row(n, len(worker_groups(cfg)),
              float(np.percentile(applied, 50)) if applied.size else nan,
              float(np.percentile(applied, 99)) if applied.size else nan, total)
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
            f"load average {load0:.1f} at the start, {load_end:.1f} at the end"), row


def figure(path: Path, rows: list[Row], cores: int) -> None:
    """Latency (p50, p99) and the whole loop's CPU a tick against the bank's size, one line per
    grouping (worker processes per core), with the targets of docs/benchmarks.md."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.8), layout="constrained")
    lat, cpu_ax = fig.subplots(1, 2)
    by: dict[str, list[Row]] = {}
    for r in rows:
        per_core = r.processes / cores
        label = ("one process per hypothesis" if r.processes == r.n
                 else f"{per_core:g} worker processes a core")
        by.setdefault(label, []).append(r)
    for i, (label, rs) in enumerate(sorted(by.items())):
        rs.sort(key=lambda r: r.n)
        n = [r.n for r in rs]
        color = f"C{i}"
        lat.plot(n, [r.p99_ms for r in rs], "o-", color=color, label=f"p99, {label}")
        lat.plot(n, [r.p50_ms for r in rs], "x:", color=color, label=f"p50, {label}")
        cpu_ax.plot(n, [r.cpu_all_ms for r in rs], "o-", color=color, label=label)
    for n_target, ms_target in TARGET_P99_MS.items():
        lat.plot([n_target], [ms_target], "r_", ms=18, mew=2)
    lat.plot([], [], "r_", ms=12, mew=2, label="target p99")
    for ax in (lat, cpu_ax):
        ax.set_xscale("log", base=2)
        sizes = sorted({r.n for r in rows})
        ax.set_xticks(sizes, [str(s) for s in sizes])
        ax.set_xlabel("hypotheses N")
        ax.grid(True, which="both", alpha=0.3)
    lat.set_ylabel("z(k) published → u(k) applied [ms]")
    lat.set_title("latency at 10 Hz")
    lat.legend(fontsize=7)
    cpu_ax.axhline(100.0 * cores, color="tab:gray", ls=":", lw=1,
                   label=f"{cores} cores × 100 ms")
    cpu_ax.set_ylabel("CPU per tick, every process [ms]")
    cpu_ax.set_title("CPU of the whole loop")
    cpu_ax.set_ylim(bottom=0)
    cpu_ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def new_pid(dr: DistributedRun, name: str, old: int | None, timeout: float
            ) -> tuple[int, float] | None:
    """The killed process's new pid (a restart, or the spare that took its name) and the wall
    time it was first seen, polled at each tick (bounded)."""
    assert dr.supervisor is not None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pid = dr.supervisor.pid(name)
        if pid is not None and pid != old:
            return pid, time.monotonic()
        dr.wait_tick(dr.tick + 1, timeout=0.1)
    return None


def killed_text(sim: Simulation, fault: Fault, back: tuple[int, float] | None, seen: Seen,
                per_worker: int) -> str:
    """The kill's part of the line: its tick, the ticks missed around it, the replica applied
    before and after, and when the killed process was back."""
    done = sim.summary["loop"]["faults"][0]
    k, sent = int(done["tick"]), float(done["sent_monotonic"])
    pm = np.asarray(sim["published_monotonic"])
    missed = np.asarray(sim["missed"], dtype=bool)
    w = round(AROUND_S * 10)
    fid = np.asarray(sim["applied_fid"]).astype(str)

    def applied(ticks: slice) -> str:
        got = Counter(fid[ticks][~missed[ticks]].tolist())
        return " ".join(f"{f} {got[f]}" for f in sorted(got))

    text = (f"{fault.target} killed at tick {k}: missed {int(missed[max(0, k - w):k].sum())} "
            f"in the {AROUND_S:g} s before, {int(missed[k:k + w].sum())} in the {AROUND_S:g} s "
            f"after, {int(missed[k:].sum())} from the kill on; ticks applied per replica "
            f"{applied(slice(max(0, k - w), k))} before, {applied(slice(k, k + w))} after")
    if back is not None:
        text += f"; new pid {back[0]} {back[1] - sent:.2f} s after the kill"
    if fault.target.startswith("fusion-"):
        with seen.lock:
            again = sorted(t for t in seen.controls.get(fault.target.removeprefix("fusion-"),
                                                        {}).values() if t > sent + 0.1)
        text += (f", its first control again {again[0] - sent:.2f} s after the kill"
                 if again else ", no control from it again")
    elif fault.target == "router":
        with seen.lock:
            seen_again = [(kk, t) for kk, t in seen.progress if t > sent + 0.1]
        text += (f", a client saw tick {seen_again[0][0]} {seen_again[0][1] - sent:.2f} s "
                 f"after the kill" if seen_again else ", a client saw no tick again")
    else:
        alive = np.asarray(sim["alive"]).reshape(len(pm), -1)[:, :per_worker]
        gone = np.flatnonzero(~alive[k:].all(axis=1))
        text += (f", its hypotheses out {len(gone)} ticks"
                 + (f" (ticks {k + gone[0]}..{k + gone[-1]})" if len(gone) else ""))
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", default=[], metavar="N:SECONDS",
                    help="a run of N workers for SECONDS (default 64:600 and 128:120)")
    ap.add_argument("--keep", type=Path, help="keep the runs (logs) in this directory")
    ap.add_argument("--figure", type=Path, metavar="PNG",
                    help="plot latency and CPU a tick against N, one line per grouping")
    ap.add_argument("--kill", type=Kill.parse, metavar="ROLE:SECONDS",
                    help="SIGKILL a process of ROLE (worker, fusion: the applied replica, "
                         "router) at this scenario time")
    args = ap.parse_args(argv)
    runs = [tuple(int(x) for x in r.split(":")) for r in args.run or ["64:600", "128:120"]]
    print(f"nproc {report.machine_info()['nproc']}, load average {report.load1():.2f}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_realtime_") as tmp:
        work = args.keep or Path(tmp)
        rows = []
        for n, seconds, *k in runs:
            line, row = one(n, float(seconds), work, k[0] if k else None, args.kill)
            print(line, flush=True)
            rows.append(row)
    if args.figure is not None:
        figure(args.figure, rows, os.cpu_count() or 1)
        print(f"figure: {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
