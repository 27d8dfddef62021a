"""Memory of a long-running plant: RSS growth per tick of ``pac.plant.service.main`` in
lockstep with ``forever`` (a launch manifest's plant), with and without ``--record``.

    .venv/bin/python bench/bench_files.py                  # 60 000 ticks, both cases
    .venv/bin/python bench/bench_files.py --ticks 20000

The plant runs in this process on the in-memory bus; a thread answers every measurement with
a control of replica ``a`` (the fusion replica's part, without the bank), so the process's
RSS growth is the plant's. Growth per tick is (RSS at the last tick − RSS at tick 2 000) /
the ticks in between: the warm-up (imports, first allocations) is left out. It also prints
the engine's peak memory per run and tick (tracemalloc), from which
``pac.engine.simulate.memory_estimate`` is fitted. The section of docs/benchmarks.md is
"Files and bounded memory".
"""

from __future__ import annotations

import argparse
import logging
import queue
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

from pac import wire
from pac.bus import MemoryBus, MemoryNetwork
from pac.core import scenario
from pac.plant import service
from pac.runtime import LoopRef

WARMUP = 2_000
RUN = "bench"


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def plant_growth(ticks: int, record: Path | None) -> tuple[float, int, float]:
    """(RSS growth per tick [B], ticks run, wall [s]) of a lockstep forever plant."""
    sc = scenario.load("sim1")
    net = MemoryNetwork()
    loop = LoopRef(scenario=sc, run_id=RUN, fusion_ids=("a",))
    cfg = service.PlantConfig(loop=loop, speed=None, forever=True, record=record)
    stop = threading.Event()
    measurements: queue.Queue[bytes] = queue.Queue()
    samples: dict[int, int] = {}
    fusion = MemoryBus(net)
    fusion.subscribe(wire.measurement_key(), lambda _k, p: measurements.put(bytes(p)))

    def answer() -> None:  # the replica: a control for every measurement
        key = wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a")
        ids = sc.hypothesis_ids
        while not stop.is_set():
            try:
                payload = measurements.get(timeout=0.5)
            except queue.Empty:
                continue
            m = wire.decode_measurement(payload)
            if m.k in (WARMUP, ticks):
                samples[m.k] = rss_bytes()
            if m.k >= ticks:
                stop.set()
                return
            fusion.publish(key, wire.FusionControl(
                run=RUN, epoch=m.epoch, k=m.k, fid="a", u=0.01,
                posterior={w: 1.0 / len(ids) for w in ids},
                x=(m.z, 0.0, 0.0), alive=ids, missing=(), fallback=False, rejected=0).encode())

    responder = threading.Thread(target=answer, daemon=True)
    responder.start()
    t0 = time.perf_counter()
    service.main(cfg, stop, bus_factory=lambda _c: MemoryBus(net))
    wall = time.perf_counter() - t0
    responder.join(5.0)
    fusion.close()
    return (samples[ticks] - samples[WARMUP]) / (ticks - WARMUP), ticks, wall


def engine_bytes() -> list[tuple[int, int, int, float]]:
    """(mc, ticks, hypotheses, tracemalloc peak per run and tick [B]) of sim1."""
    from pac.engine.simulate import simulate

    out = []
    for mc, duration in ((50, 30.0), (200, 30.0), (200, 60.0)):
        sc = scenario.load("sim1").with_duration(duration)
        tracemalloc.start()
        simulate(sc, mc=mc, seed=0)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out.append((mc, sc.steps, len(sc.hypotheses), peak / (mc * sc.steps)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=60_000)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the last tick's "no control" warning
    print("| plant (lockstep, forever) | ticks | RSS growth per tick [B] | wall [s] |")
    print("|---|---|---|---|")
    growth, n, wall = plant_growth(args.ticks, None)
    print(f"| no --record | {n} | {growth:.0f} | {wall:.1f} |")
    with tempfile.TemporaryDirectory() as d:
        growth, n, wall = plant_growth(args.ticks, Path(d) / "plant_record.msgpack")
        size = (Path(d) / "plant_record.msgpack").stat().st_size
        print(f"| --record (streamed, {size / n:.0f} B a tick on disk) | {n} | {growth:.0f} | "
              f"{wall:.1f} |")
    print()
    print("| engine: mc | ticks | hypotheses | tracemalloc peak per run and tick [B] |")
    print("|---|---|---|---|")
    for mc, S, H, b in engine_bytes():
        print(f"| {mc} | {S} | {H} | {b:.0f} |")


if __name__ == "__main__":
    main()
