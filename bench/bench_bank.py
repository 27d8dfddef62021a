"""Banks of 32 and 64 workers: does every worker's report reach fusion, and how fast is the loop?

    .venv/bin/python bench/bench_bank.py                 # 10 starts at 32 and 64, then a rate run
    .venv/bin/python bench/bench_bank.py --starts 3 --sizes 64 --rate-ticks 0
    .venv/bin/python bench/bench_bank.py --starts 1 --sizes 32 --rate-ticks 0  # the shortest
    .venv/bin/python bench/bench_bank.py --starts 20 --sizes 32 --ticks 40 --rate-ticks 0

1. Starts: ``--starts`` short lockstep runs (``--ticks`` ticks, two fusion replicas) per bank
   size, each a fresh ``pac.deploy.run.DistributedRun`` on a fresh port, ``--per-worker``
   hypotheses per worker process (default: ``pac run``'s for the bank and this machine). A
   worker is *silent* in a run when it is in no fused tick's ``alive`` set; *late* when it is
   missing from tick 0's; a tick after the first is *partial* when not every hypothesis is in
   its applied control. A start passes with no silent worker, no partial tick and no tick
   missed.
2. Rate: one lockstep run of ``--rate-ticks`` ticks with 64 workers; ticks/s from the plant
   record's ``published_monotonic`` (startup excluded).

Every process is ended by pid (the run's supervisor); every port comes from ``free_tcp_port``.
It prints its results only: the section "## Banks of 32 and 64 workers" of docs/benchmarks.md
is written by hand from them.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac.bus import free_tcp_port
from pac.core.scenario import Scenario
from pac.core.scenario import load as load_scenario
from pac.deploy.run import RunConfig, run


def grid_scenario(n: int, ticks: int, directory: Path) -> Scenario:
    """sim1 with an n = J × C grid (8 × 8 for 64, 8 × 4 for 32, 4 × 1 for 4: J0·linspace(1, 4,
    min(n, 8)), C0 times linspace(1, 2, n / min(n, 8))), written to TOML."""
    text = resources.files("pac.core.scenarios").joinpath("sim1.toml").read_text()
    nj = min(n, 8)
    js = ", ".join(repr(float(f)) for f in np.linspace(1.0, 4.0, nj))
    cs = ", ".join(repr(150.0 * float(f)) for f in np.linspace(1.0, 2.0, n // nj))
    lines = []
    for line in text.splitlines():
        if line.startswith("J_factors ="):
            line = f"J_factors = [{js}]\nC = [{cs}]"
        elif line.startswith("ids ="):
            continue  # the grid's default ids j<J>c<C>
        elif line.startswith("name ="):
            line = f'name = "bank-{n}"'
        lines.append(line)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"bank_{n}.toml"
    path.write_text("\n".join(lines) + "\n")
    return load_scenario(path).with_duration(ticks * 0.1)


@dataclass(frozen=True)
class Start:
    workers: int
    silent: list[str]  # in no fused tick
    late: list[str]  # not in tick 0
    partial: list[int]  # ticks after the first without every hypothesis in the control
    startup_s: float
    rate: float
    missed: int
    load: float  # the 1-minute load average at its start

    @property
    def passed(self) -> bool:
        return not self.silent and not self.partial and not self.missed


def start(n: int, ticks: int, workdir: Path, tag: str, per_worker: int | None = 1) -> Start:
    sc = grid_scenario(n, ticks, workdir)
    cfg = RunConfig(scenario=sc, out=workdir / f"run_{n}_{tag}", speed=None,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", startup_timeout=300.0,
                    hypotheses_per_worker=per_worker)
    load, t0 = report.load1(), time.monotonic()
    sim = run(cfg, timeout=600.0 + ticks / 10.0)
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    pm = sim["published_monotonic"]
    ids = sc.hypothesis_ids
    return Start(workers=n, silent=[ids[i] for i in np.flatnonzero(~alive.any(axis=0))],
                 late=[ids[i] for i in np.flatnonzero(~alive[0])],
                 partial=[int(k) + 1 for k in np.flatnonzero(~alive[1:].all(axis=1))],
                 startup_s=float(pm[0] - t0),
                 rate=float((len(pm) - 1) / (pm[-1] - pm[0])) if len(pm) > 1 else float("nan"),
                 missed=int(sim.summary["loop"]["missed_ticks"]), load=load)


def start_line(s: Start, i: int) -> str:
    return (f"  {s.workers} workers, start {i + 1}: {len(s.silent)} silent {s.silent}, "
            f"{len(s.late)} missing at tick 0, {len(s.partial)} partial ticks "
            f"{s.partial[:8]}, startup {s.startup_s:.1f} s, missed {s.missed}, "
            f"load average {s.load:.1f}")


def size_summary(n: int, starts: list[Start]) -> str:
    bad = sum(1 for s in starts if s.silent)
    return (f"{n} workers: {sum(1 for s in starts if s.passed)} of {len(starts)} starts "
            f"passed; {bad} with silent workers, "
            f"{sum(len(s.silent) for s in starts)} silent in all; "
            f"{sum(1 for s in starts if s.partial)} with partial ticks after the first, "
            f"{sum(len(s.partial) for s in starts)} in all; "
            f"{sum(1 for s in starts if s.late)} starts with workers missing at tick 0; "
            f"startup median {np.median([s.startup_s for s in starts]):.1f} s "
            f"(max {max(s.startup_s for s in starts):.1f} s)")


def rate_line(s: Start, ticks: int, load: float) -> str:
    return (f"{s.workers} workers lockstep, {ticks} ticks: {s.rate:.1f} ticks/s, "
            f"{len(s.silent)} silent, missed {s.missed}, load average {load:.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--sizes", type=lambda s: [int(x) for x in s.split(",")], default=[32, 64])
    ap.add_argument("--ticks", type=int, default=5, help="ticks of each start")
    ap.add_argument("--rate-ticks", type=int, default=600, help="0: no rate run")
    ap.add_argument("--per-worker", type=int, default=None,
                    help="hypotheses per worker process of the starts (default: pac run's)")
    ap.add_argument("--keep", type=Path, help="keep the runs (logs) in this directory")
    args = ap.parse_args(argv)
    print(f"nproc {report.machine_info()['nproc']}, load average {report.load1():.2f}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_bank_") as tmp:
        work = args.keep or Path(tmp)
        for n in args.sizes:
            starts = []
            for i in range(args.starts):
                starts.append(start(n, args.ticks, work, str(i), args.per_worker))
                print(start_line(starts[-1], i), flush=True)
            print(size_summary(n, starts), flush=True)
        if args.rate_ticks:
            s = start(64, args.rate_ticks, work, "rate")
            print(rate_line(s, args.rate_ticks, report.load1()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
