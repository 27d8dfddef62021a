"""Why a report misses fusion's real-time deadline: one traced real-time ``pac run`` (10 Hz, a
J x C grid of ``bench_bank.grid_scenario``, K hypotheses per worker process, two replicas, one
spare, fusion's deadline half a tick) and, for every hypothesis left out of a replica's fused
control, where the time went.

    .venv/bin/python bench/bench_late.py --run 64:180:8
    .venv/bin/python bench/bench_late.py --run 64:120:8 --freeze both   # before and after

Every process of the run loads ``bench/trace/sitecustomize.py`` (its folder first on their
``PYTHONPATH``, ``PAC_TRACE_DIR`` set): garbage collections, the arrival of each measurement
and report on zenoh's callback thread, each worker process's filtering of a tick, each tick a
replica fuses and the workers it left out, and CPU per thread, all on the machine's monotonic
clock. Per left-out (replica, tick, hypothesis) the script prints, from the plant's
publication of z(k): when the measurement reached the worker process, when its main thread
began and ended the tick, when the report reached the replica, the replica's deadline, and the
garbage collections that overlapped (in the worker process, the replica, the plant); then a
tally of the causes, the longest collections per role and the CPU per thread name. The
section "10 Hz with 64 and 128 workers" of docs/benchmarks.md is written from it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report
from bench_bank import grid_scenario

from pac.bus import free_tcp_port
from pac.deploy.run import DistributedRun, RunConfig

TRACE = Path(__file__).resolve().parent / "trace"


def traced_run(n: int, seconds: float, per: int, work: Path, freeze: bool,
               switch: float | None = None) -> tuple[Any, RunConfig, Path]:
    """One real-time run with every process traced (``freeze``: the services freeze their
    start-up heap, as they do; else not, as before); its outputs, config and trace folder."""
    tag = f"{n}_{per}_{'freeze' if freeze else 'nofreeze'}_{switch or 'default'}"
    trace = work / f"trace_{tag}"
    trace.mkdir(parents=True, exist_ok=True)
    os.environ["PAC_TRACE_DIR"] = str(trace)
    if freeze:
        os.environ.pop("PAC_TRACE_NO_FREEZE", None)
    else:
        os.environ["PAC_TRACE_NO_FREEZE"] = "1"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(TRACE), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])
    sc = grid_scenario(n, round(seconds * 10), work)
    cfg = RunConfig(scenario=sc, out=work / f"late_{tag}", speed=1.0,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", startup_timeout=300.0,
                    hypotheses_per_worker=per)
    with DistributedRun(cfg) as dr:
        dr.wait(timeout=2 * seconds + 300.0)
    sim = dr.result()
    end = time.monotonic() + 10.0  # the processes write their traces as they exit
    while time.monotonic() < end and len(list(trace.glob("*.json"))) < 4:
        time.sleep(0.1)
    return sim, cfg, trace


def ids_of(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--id"]


def overlapping(gcs: list[list[float]], t0: float, t1: float) -> list[str]:
    return [f"gen{int(g)} {1e3 * d:.1f} ms" for s, d, g, _ in gcs if s < t1 and s + d > t0]


def analyse(sim: Any, cfg: RunConfig, trace: Path) -> list[str]:
    procs = [json.loads(p.read_text()) for p in sorted(trace.glob("*.json"))]
    pub = np.asarray(sim["published_monotonic"])
    worker_of: dict[str, dict[str, Any]] = {}
    fusion: dict[str, dict[str, Any]] = {}
    plant: dict[str, Any] | None = None
    for p in procs:
        if p["role"] == "worker":
            for wid in ids_of(p["argv"]):
                worker_of.setdefault(wid, p)  # the first process that hosted it
        elif p["role"] == "fusion":
            fusion[ids_of(p["argv"])[0]] = p
        elif p["role"] == "plant":
            plant = p
    lines = [f"{len(procs)} processes traced"]
    causes: Counter[str] = Counter()
    left_ticks: dict[str, set[int]] = defaultdict(set)
    rows = []
    for fid, fp in sorted(fusion.items()):
        arrived = {(k, key.rsplit("/", 2)[-2]): t for t, kind, k, key in fp["arrivals"]
                   if kind == "r"}
        meas_at = {k: t for t, kind, k, _ in fp["arrivals"] if kind == "m"}
        for t_fused, k, seen, missing in fp["fused"]:
            if not missing or seen is None or k >= len(pub):
                continue
            left_ticks[fid].add(k)
            for wid in missing:
                wp = worker_of.get(wid)
                if wp is None:
                    continue
                w_meas = next((t for t, kind, kk, _ in wp["arrivals"] if kk == k), None)
                step = next(((t0, t1) for kk, t0, t1 in wp["steps"] if kk == k), None)
                rep = arrived.get((k, wid))
                ms = {"z->worker": w_meas, "step start": step and step[0],
                      "step end": step and step[1], "report at replica": rep,
                      "z at replica": meas_at.get(k), "fused": t_fused}
                rel = {name: None if t is None else 1e3 * (t - pub[k]) for name, t in ms.items()}
                gc_w = overlapping(wp["gc"], pub[k], rep if rep is not None else t_fused)
                gc_f = overlapping(fp["gc"], pub[k], t_fused)
                gc_p = overlapping(plant["gc"] if plant else [], pub[k] - 0.05, pub[k])
                if w_meas is None or step is None:
                    cause = "the worker never filtered tick k"
                elif rel["z->worker"] is not None and rel["z->worker"] > 20:
                    cause = "measurement late at the worker"
                elif gc_w:
                    cause = "a collection in the worker process"
                elif rel["step start"] - rel["z->worker"] > 20:  # type: ignore[operator]
                    cause = "worker's main thread late to the measurement"
                elif rel["step end"] - rel["step start"] > 20:  # type: ignore[operator]
                    cause = "worker's step long"
                elif rep is None:
                    cause = "report never reached the replica"
                elif gc_f:
                    cause = "a collection in the replica"
                else:
                    cause = "report late to the replica's callback"
                causes[cause] += 1
                rows.append((k, fid, wid, rel, gc_w, gc_f, gc_p, cause))
    applied_partial = np.flatnonzero(~np.asarray(sim["alive"]).all(axis=1)
                                     & ~np.asarray(sim["missed"], dtype=bool))
    more = " ..." if len(applied_partial) > 20 else ""
    lines.append(f"ticks with a hypothesis left out: replica a {len(left_ticks['a'])}, "
                 f"b {len(left_ticks['b'])}; in the applied control {len(applied_partial)} "
                 f"(ticks {applied_partial[:20].tolist()}{more})")
    lines.append("causes (replica, tick, hypothesis): " + ", ".join(
        f"{c} {v}" for c, v in causes.most_common()))
    for k, fid, wid, rel, gc_w, gc_f, gc_p, cause in rows[:60]:
        times = ", ".join(f"{name} {'-' if v is None else f'{v:.1f}'}" for name, v in rel.items())
        lines.append(f"  tick {k} ({k / 10:.1f} s) replica {fid} {wid}: {times} ms; gc worker "
                     f"{gc_w or '-'}, replica {gc_f or '-'}, plant {gc_p or '-'}; {cause}")
    lines += transit(procs, pub)
    for role in ("plant", "worker", "fusion"):
        gcs = [g for p in procs if p["role"] == role for g in p["gc"] if g[0] >= pub[0]]
        full = [f"tick {k}: {1e3 * d:.1f} ms{last_report(p, k, pub)}"
                for p in procs if p["role"] == role for s, d, g, _ in p["gc"]
                if g == 2 and s >= pub[0] and (k := int(np.searchsorted(pub, s)) - 1) >= 0]
        lines.append(f"{role}: full collections from tick 0 on: {full or 'none'}")
        passes = [d for p in procs if p["role"] == role for s, d in p.get("linger", [])
                  if s >= pub[0]]
        if passes:
            lines.append(f"{role}: linger guard passes {len(passes)}, median "
                         f"{1e3 * float(np.median(passes)):.2f} ms, max {1e3 * max(passes):.1f} ms")
        by_gen = {g: [d for _, d, gg, _ in gcs if gg == g] for g in (0, 1, 2)}
        lines.append(f"{role}: collections from tick 0 on " + ", ".join(
            f"gen{g} {len(v)} (max {1e3 * max(v, default=0):.1f} ms)" for g, v in by_gen.items()))
        threads: Counter[str] = Counter()
        for p in procs:
            if p["role"] == role:
                threads.update(p["threads"])
        nproc = sum(1 for p in procs if p["role"] == role)
        lines.append(f"{role}: CPU s per thread name, summed over {nproc} processes: " + ", ".join(
            f"{name} {v:.1f}" for name, v in threads.most_common(8)))
    return lines


def last_report(p: dict[str, Any], k: int, pub: np.ndarray) -> str:
    """For a replica: when it fused tick k (the tick a collection fell in) and k + 1, and when
    its last report of each came, after z of that tick."""
    if p["role"] != "fusion":
        return ""
    out = []
    for j in (k, k + 1):
        last = max((t for t, kind, kk, _ in p["arrivals"] if kind == "r" and kk == j),
                   default=None)
        fused = next((t for t, kk, _, _ in p["fused"] if kk == j), None)
        if last is not None and fused is not None and j < len(pub):
            out.append(f"tick {j} fused {1e3 * (fused - pub[j]):.1f} ms, its last report "
                       f"{1e3 * (last - pub[j]):.1f} ms after z")
    return f" ({'; '.join(out)})" if out else ""


def transit(procs: list[dict[str, Any]], pub: np.ndarray) -> list[str]:
    """Per replica, the percentiles of each report's way from its worker's step to the
    replica's callback, and from there to the replica's main thread."""
    ended: dict[tuple[str, int], float] = {}
    for p in procs:
        if p["role"] == "worker":
            for k, _, t1 in p["steps"]:
                for wid in ids_of(p["argv"]):
                    ended[(wid, k)] = t1
    lines = []
    for p in procs:
        if p["role"] != "fusion":
            continue
        way: list[float] = []
        queued: dict[tuple[str, int], float] = {}
        for t, kind, k, key in p["arrivals"]:
            if kind == "r" and (key.rsplit("/", 2)[-2], k) in ended:
                way.append(t - ended[(key.rsplit("/", 2)[-2], k)])
                queued.setdefault((key, k), t)
        taken = [t - queued[(key, k)] for t, k, key in p["handled"] if (key, k) in queued]
        for name, v in (("worker's step end -> replica's callback", way),
                        ("replica's callback -> its main thread", taken)):
            a = 1e3 * np.asarray(v)
            lines.append(f"replica {ids_of(p['argv'])[0]}: {name}: p50 / p90 / p99 / max "
                         + " / ".join(f"{np.percentile(a, q):.1f}" for q in (50, 90, 99, 100))
                         + f" ms; over 20 ms {int((a > 20).sum())} of {a.size}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="64:180:8", metavar="N:SECONDS:K")
    ap.add_argument("--switch", type=float, action="append", default=[], metavar="SECONDS",
                    help="the processes' GIL switch interval; several: one run each, in turn")
    ap.add_argument("--freeze", default="on", choices=("on", "off", "both"),
                    help="the services freeze their start-up heap (on: as they do; off: as "
                         "before; both: off then on, one after the other)")
    ap.add_argument("--keep", type=Path, help="keep the run and its traces in this directory")
    args = ap.parse_args(argv)
    n, seconds, per = (int(x) for x in args.run.split(":"))
    print(f"nproc {report.machine_info()['nproc']}, load average {report.load1():.2f}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_late_") as tmp:
        freezes = {"on": [True], "off": [False], "both": [False, True]}[args.freeze]
        for freeze, switch in itertools.product(freezes, args.switch or [None]):
            if switch is None:
                os.environ.pop("PAC_TRACE_SWITCH_S", None)
            else:
                os.environ["PAC_TRACE_SWITCH_S"] = repr(switch)
            load0 = report.load1()
            sim, cfg, trace = traced_run(n, float(seconds), per, args.keep or Path(tmp), freeze,
                                         switch)
            loop = sim.summary["loop"]
            lat = np.asarray(sim["latency_s"], dtype=float)
            lat = lat[np.isfinite(lat)] * 1e3
            interval = "default" if switch is None else f"{1e3 * switch:g} ms"
            print(f"{n} workers, {per} per process, {seconds} s, heap frozen "
                  f"{'yes' if freeze else 'no'}, switch interval {interval}: missed "
                  f"{loop['missed_ticks']}, z->u p50/p99/max {np.percentile(lat, 50):.1f} / "
                  f"{np.percentile(lat, 99):.1f} / {lat.max():.1f} ms; load average "
                  f"{load0:.1f} at the start, {report.load1():.1f} at the end", flush=True)
            for line in analyse(sim, cfg, trace):
                print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
