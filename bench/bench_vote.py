"""The cost of the plant's vote: sim1 with 2 fusion replicas (the first valid control is
applied) and with 3 (a control two replicas agree on: ``pac.core.replicas``), in lockstep and
in real time x2.

    .venv/bin/python bench/bench_vote.py              # 3 lockstep runs + 1 real-time run each
    .venv/bin/python bench/bench_vote.py --repeats 1 --duration 10

Per run: the plant's latency from z(k) published to u(k) applied (``summary["loop"]
["latency_s"]``, p50/p90/p99), in lockstep the tick rate (ticks per second of the plant's
``published_monotonic``, from tick 1 to the last), missed ticks and disagreements. Runs of 2
and 3 replicas alternate, so that the machine's load falls on both alike; the load average is
printed at the start and the end. One markdown table row per run, as it finishes.

The loop is ``pac.deploy.run.run`` (every process started and ended by its supervisor, by pid).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac.bus import free_tcp_port
from pac.core import scenario
from pac.deploy.run import RunConfig, run

COLUMNS = ("replicas", "mode", "run", "latency p50 [ms]", "p90 [ms]", "p99 [ms]", "ticks/s",
           "missed", "disagreements")


def one(replicas: int, lockstep: bool, duration: float, out: Path) -> list[str]:
    sc = scenario.load("sim1").with_duration(duration)
    cfg = RunConfig(scenario=sc, out=out, seed=6, speed=None if lockstep else 2.0,
                    fusion=replicas, fusion_deadline=None if lockstep else 0.04,
                    plant_deadline=None if lockstep else 1.0,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    sim = run(cfg, timeout=300.0)
    loop = sim.summary["loop"]
    lat = loop["latency_s"]
    published = np.asarray(sim["published_monotonic"])
    rate = (published.size - 2) / (published[-1] - published[1]) if lockstep else float("nan")
    return [str(replicas), "lockstep" if lockstep else "real time x2", out.name,
            report.ms(lat.get("p50")), report.ms(lat.get("p90")), report.ms(lat.get("p99")),
            f"{rate:.0f}" if lockstep else "–", str(loop["missed_ticks"]),
            str(loop["disagreements"])]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="lockstep runs per replica count")
    p.add_argument("--duration", type=float, default=20.0, help="scenario seconds per run")
    args = p.parse_args(argv)
    print(f"# vote cost: load average {report.load1():.1f} at start, "
          f"{time.strftime('%Y-%m-%d %H:%M')}", flush=True)
    print(report.table_row(COLUMNS), report.table_rule(len(COLUMNS)), sep="\n", flush=True)
    with tempfile.TemporaryDirectory(prefix="pac-vote-") as tmp:
        plan = [(n, True, i) for i in range(args.repeats) for n in (2, 3)]
        plan += [(n, False, 0) for n in (2, 3)]
        for n, lockstep, i in plan:
            out = Path(tmp) / f"{n}-{'lockstep' if lockstep else 'rt'}-{i}"
            print(report.table_row(one(n, lockstep, args.duration, out)), flush=True)
    print(f"\nload average {report.load1():.1f} at the end", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
