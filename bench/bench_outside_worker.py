"""An outside worker (examples/worker_minimal.py) against the product's, and how fast a run's
processes end after its plant (docs/worker.md, docs/protocol.md §7 "The end of a run").

    .venv/bin/python bench/bench_outside_worker.py     # the numbers of docs/benchmarks.md,
                                                       #   "Outside workers"
    .venv/bin/python bench/bench_outside_worker.py --runs 1 --duration 10

Per run, two lockstep `pac run sim1` loops on this machine: every worker the product's, then
j2 left to the example worker (`--external j2`). Printed: the loop's latency z(k) → u(k)
(p50, p90 over the run's ticks, from summary.json) and, from the processes' log lines, how
long after the plant's last line ("plant done") each worker and replica logged that the plant
ended the run; for the example, when its process exited.
"""

from __future__ import annotations

import argparse
import datetime as dt
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pac
from pac.bus import free_tcp_port

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "worker_minimal.py"
STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def stamp(log: Path, needle: str) -> float | None:
    """The time of the first log line holding ``needle`` [s since the epoch]."""
    for line in log.read_text(errors="replace").splitlines():
        m = STAMP.match(line)
        if m and needle in line:
            return dt.datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    return None


def one_run(out: Path, duration: float, external: bool) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = [sys.executable, "-m", "pac.cli", "run", "sim1", "--lockstep", "--duration",
            str(duration), "--endpoint", endpoint, "--out", str(out)]
    worker = None
    exited: list[float] = []
    with (out.parent / f"{out.name}.out").open("wb") as log:
        run = subprocess.Popen([*argv, *(["--external", "j2"] if external else [])],
                               stdout=log, stderr=subprocess.STDOUT)
        if external:
            worker = subprocess.Popen([sys.executable, str(EXAMPLE), "--id", "j2",
                                       "--endpoint", endpoint], stdout=subprocess.DEVNULL)
            proc = worker
            threading.Thread(target=lambda: (proc.wait(), exited.append(time.time())),
                             daemon=True).start()
        assert run.wait(timeout=300) == 0, f"pac run failed: see {log.name}"
    done = stamp(out / "logs" / "plant.log", "plant done")
    assert done is not None
    res: dict[str, float] = {}
    if worker is not None:
        worker.wait(timeout=60)
        end = time.monotonic() + 5.0
        while not exited and time.monotonic() < end:  # the waiting thread's stamp
            time.sleep(0.01)
        res["example worker exited"] = exited[0] - done
    lat = pac.load(out).summary["loop"]["latency_s"]
    res["latency p50 ms"], res["latency p90 ms"] = 1e3 * lat["p50"], 1e3 * lat["p90"]
    for log in sorted((out / "logs").glob("*.log")):
        t = stamp(log, "the plant ended the run")
        if t is not None:
            res[f"{log.stem} ended"] = t - done
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0, help="scenario seconds per run")
    args = ap.parse_args()
    rows: dict[str, dict[str, list[float]]] = {"product": {}, "external j2": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for name in rows:
                res = one_run(Path(tmp) / f"{name.replace(' ', '-')}-{i}", args.duration,
                              external=name != "product")
                for k, v in res.items():
                    rows[name].setdefault(k, []).append(v)
    print(f"sim1 lockstep, {args.duration:g} s, {args.runs} runs each (min / max):")
    for name, row in rows.items():
        print(f"  {name}:")
        for k, vs in row.items():
            unit = "" if k.endswith("ms") else " ms"
            scale = 1.0 if k.endswith("ms") else 1e3
            print(f"    {k:28s} {scale * min(vs):8.1f} / {scale * max(vs):8.1f}{unit}")


if __name__ == "__main__":
    main()
