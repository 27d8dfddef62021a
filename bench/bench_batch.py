"""A fusion replica's CPU per tick for a bank's reports one message each against one batch per
worker process (docs/protocol.md §6.3.1), in-process on the in-memory bus: no zenoh, so what
it measures is the replica's own work on the messages — decode, key parse, the checks
(`pac.fusion.plausibility`), eq. (6) and its control — without zenoh's callback and hand-off.

The reports are the real ones: worker processes (`WorkerGroup`) of the `bench_bank` grid run
on the same measurements, one hypothesis each (what they publish alone) and K each (their
batches); each replica takes one tick's messages and fuses it, timed with
`time.thread_time` (CPU of this thread), the best tick-median of ``--rounds`` rounds. Run
from the sources of a tree without batches (``--before``: `git archive` of an older main) it
measures the reports alone only.

    .venv/bin/python bench/bench_batch.py --run 64:8 --run 128:16 --run 16:4
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_bank import grid_scenario

from pac import wire
from pac.bus import MemoryNetwork
from pac.core.scenario import Scenario
from pac.fusion.service import Fusion, FusionConfig
from pac.runtime import LoopRef
from pac.workers.service import WorkerConfig, WorkerGroup

RUN = "bench"
BATCHES = hasattr(Fusion, "on_batch")  # a tree with batches of reports


def published(sc: Scenario, per_process: int, ticks: int) -> list[list[tuple[str, bytes]]]:
    """Per tick, the (key, payload) of every report message the bank's worker processes of
    ``per_process`` hypotheses publish, measurement by measurement."""
    net = MemoryNetwork()
    out: list[list[tuple[str, bytes]]] = [[] for _ in range(ticks)]
    tick = [0]
    exprs = [wire.worker_reports_expr()]
    if BATCHES:
        exprs.append(wire.worker_batches_expr())
    for expr in exprs:
        net.bus().subscribe(expr, lambda key, p: out[tick[0]].append((key, p)))
    loop = LoopRef(sc, RUN, fusion_ids=("a",))
    ids = sc.hypothesis_ids
    groups = [WorkerGroup(WorkerConfig(loop, ids[i], more=tuple(ids[i + 1:i + per_process])),
                          net.bus()) for i in range(0, len(ids), per_process)]
    for k in range(ticks):
        tick[0] = k
        m = wire.Measurement(run=RUN, epoch=1, k=k, t=0.1 * k, z=0.3 * k, u_applied=0.0,
                             psi_cmd=0.0).encode()
        for g in groups:
            g.on_measurements(g.accept([m]))
    return out


def cpu_per_tick(sc: Scenario, messages: list[list[tuple[str, bytes]]]) -> list[float]:
    """A replica's CPU [s] for each tick: its measurement, its messages, the fuse."""
    fusion = Fusion(FusionConfig(LoopRef(sc, RUN, fusion_ids=("a",)), fid="a", deadline=0.5),
                    MemoryNetwork().bus())
    for w in sc.hypothesis_ids:
        fusion.on_liveliness(wire.alive_key(wire.DEFAULT_VEHICLE, "worker", w), True)
    out = []
    for k, tick in enumerate(messages):
        m = wire.Measurement(run=RUN, epoch=1, k=k, t=0.1 * k, z=0.3 * k, u_applied=0.0,
                             psi_cmd=0.0).encode()
        t0 = time.thread_time()
        fusion.on_measurement(m, float(k))
        for key, payload in tick:
            if key.endswith("/reports"):
                fusion.on_batch(key, payload, k + 0.01)
            else:
                fusion.on_report(key, payload, k + 0.01)
        c = fusion.poll(k + 0.02)
        out.append(time.thread_time() - t0)
        assert c is not None and len(c.alive) == len(sc.hypothesis_ids), (k, c)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", default=[], metavar="N:K",
                    help="a bank of N hypotheses, K to a worker process")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.run or ["64:8", "128:16", "16:4"]:
            n, k = (int(v) for v in spec.split(":"))
            sc = grid_scenario(n, args.ticks, Path(tmp))
            variants = {"alone": published(sc, 1, args.ticks)}
            if BATCHES:
                variants["batched"] = published(sc, k, args.ticks)
                assert all(len(t) == -(-n // k) for t in variants["batched"])
            assert all(len(t) == n for t in variants["alone"])
            best = dict.fromkeys(variants, float("inf"))
            for _ in range(args.rounds):  # interleaved, the best median of each
                for name, msgs in variants.items():
                    best[name] = min(best[name], statistics.median(cpu_per_tick(sc, msgs)))
            line = (f"N = {n:3d}: fusion CPU per tick {best['alone'] * 1e3:.2f} ms with {n} "
                    f"reports ({best['alone'] / n * 1e6:.0f} µs a hypothesis)")
            if BATCHES:
                line += (f", {best['batched'] * 1e3:.2f} ms with {-(-n // k)} batches of {k} "
                         f"({best['batched'] / n * 1e6:.0f} µs a hypothesis)")
            print(line)


if __name__ == "__main__":
    main()
