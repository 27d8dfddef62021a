"""How long a SIGKILLed worker is out of the fused control, seen from outside the loop.

    .venv/bin/python bench/bench_takeover.py            # 20 kills with a spare, 20 without (~4 min)
    .venv/bin/python bench/bench_takeover.py --kills 4  # a quick look

A ``pac run`` of sim1 in real time (speed 1: 10 Hz ticks, fusion deadline 50 ms) with one worker
SIGKILLed every ``--every`` seconds (j1, j2, j3, j4 in turn). An observer — its own zenoh session
on the run's mesh, like ``pac monitor`` — records every fusion control with its arrival time.
For each kill: *out* is the first control whose alive set lacks the victim, *back* the first
control after it that has it again; the take-over time is back − out (wall clock, as the issue
measures it), and kill → back is printed beside it. The same faults run twice in this process:
with one spare (``--spares 1``, the default of ``pac run``) and with none (a fresh restart after
the supervisor's back-off) — the baseline. A full run rewrites the section "## Spare take-over"
of ``docs/benchmarks.md``.

Every process is started by ``pac.deploy.run.DistributedRun`` and ended by its supervisor (by pid);
the observer's session is closed; the port comes from ``pac.bus.free_tcp_port``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pac import wire
from pac.bus import BusConfig, ZenohBus, free_tcp_port
from pac.core import scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from docsection import replace_section

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Spare take-over"
TARGET_P50_S, TARGET_P99_S = 0.3, 0.6
OUT_WINDOW_S = 1.0  # a victim not out of the fused control within this of its kill never was


def measure(spares: int, kills: int, every: float, first: float, work: Path) -> dict[str, Any]:
    sc = scenario.load("sim1")
    ids = sc.hypothesis_ids
    faults = tuple(Fault(f"worker-{ids[i % len(ids)]}", "kill", first + every * i)
                   for i in range(kills))
    sc = sc.with_duration(first + every * kills + 3.0)
    cfg = RunConfig(scenario=sc, out=work / f"spares{spares}", speed=1.0, spares=spares,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", faults=faults)
    seen: list[tuple[float, int, frozenset[str]]] = []
    with DistributedRun(cfg) as dr:
        observer = ZenohBus(BusConfig(connect=(cfg.endpoint,)))
        try:
            def on_control(key: str, payload: bytes) -> None:  # zenoh thread: append only
                c = wire.try_decode(wire.decode_fusion_control, payload, None, run=cfg.run_id)
                if c is not None:
                    seen.append((time.monotonic(), c.k, frozenset(c.alive)))

            observer.subscribe(wire.fusion_controls_expr(cfg.vehicle), on_control)
            code = dr.wait(timeout=sc.duration * 4 + 120)
        finally:
            observer.close()
    if code != 0:
        raise RuntimeError(f"the plant exited with {code}; see {dr.log_dir}")
    sim = dr.result()
    rows = []
    for f in dr.faults_done:
        wid = f["target"].removeprefix("worker-")
        after = [s for s in seen if s[0] > f["sent_monotonic"]]
        # out within OUT_WINDOW_S of the kill, or never: the spare reported in time (a later
        # exclusion is another kill's)
        out = next((s for s in after if wid not in s[2]
                    and s[0] - f["sent_monotonic"] <= OUT_WINDOW_S), None)
        back = None if out is None else next(
            (s for s in after if s[0] > out[0] and wid in s[2]), None)
        rows.append({"wid": wid, "sent": f["sent_monotonic"],
                     "out": None if out is None else out[0],
                     "back": None if back is None else back[0],
                     "ticks_out": None if out is None or back is None else back[1] - out[1]})
    takeover = np.array([r["back"] - r["out"] for r in rows if r["back"] is not None])
    loop = sim.summary["loop"]
    return {"spares": spares, "kills": len(rows), "rows": rows, "takeover": takeover,
            "kill_to_back": np.array([r["back"] - r["sent"] for r in rows
                                      if r["back"] is not None]),
            "never_out": sum(r["out"] is None for r in rows),
            "never_back": sum(r["out"] is not None and r["back"] is None for r in rows),
            "missed": loop["missed_ticks"], "restarts": loop["restarts"]}


def stats(a: np.ndarray) -> str:
    if a.size == 0:
        return "n/a"
    p = np.percentile(a, [50, 90, 99])
    return (f"{p[0] * 1e3:.0f} / {p[1] * 1e3:.0f} / {p[2] * 1e3:.0f} / "
            f"{a.max() * 1e3:.0f} ms")


def render(results: list[dict[str, Any]], every: float, load: tuple[float, float]) -> str:
    rows = []
    for r in results:
        rows.append(f"| {'1 spare' if r['spares'] else 'no spare (fresh restart)'} | "
                    f"{r['kills']} | {stats(r['takeover'])} | {stats(r['kill_to_back'])} | "
                    f"{r['never_out']} / {r['never_back']} | {r['missed']} |")
    spare = next(r for r in results if r["spares"])
    base = next(r for r in results if not r["spares"])
    p50, p99 = (np.percentile(spare["takeover"], [50, 99]) if spare["takeover"].size
                else (np.inf, np.inf))
    ratio = (np.median(base["takeover"]) / np.median(spare["takeover"])
             if spare["takeover"].size and base["takeover"].size else float("nan"))
    ok = p50 <= TARGET_P50_S and p99 <= TARGET_P99_S
    header = ("| workers | kills | take-over p50 / p90 / p99 / max | "
              "kill → back p50 / p90 / p99 / max | never out / never back | missed ticks |")
    return f"""{SECTION}

`bench/bench_takeover.py`: sim1 in real time at 10 Hz (`pac run`, speed 1, two fusion
replicas), a worker SIGKILLed every {every:g} s (j1 … j4 in turn); an observer on the mesh records
every fusion control. Take-over = first control with the victim back in its alive set − first
control without it (wall clock); kill → back counts from the signal. "Never out": the
victim was in every control of the {OUT_WINDOW_S:g} s after its kill (the spare's first report
came before fusion's deadline), left out of the percentiles. Load average (1 min) at
start / end: {load[0]:.2f} / {load[1]:.2f} (2 cores).

{header}
|---|---|---|---|---|---|
{chr(10).join(rows)}

Target: take-over p50 ≤ 0.3 s, p99 ≤ 0.6 s — **{'met' if ok else 'NOT met'}** (p50
{p50 * 1e3:.0f} ms, p99 {p99 * 1e3:.0f} ms); the spare is {ratio:.1f}× faster than a fresh
restart (medians). A spare (`pac worker --spare`) has done its imports, computed every
hypothesis's offline sequences and opened its session on the mesh before it is needed; the
supervisor writes the dead worker's id to its stdin at the first poll after the death (50 ms),
it declares its token, hands off from fusion's state and reports from the next tick; what
remains is that poll, one tick to confirm the plant's clock and fusion's admission at the next
tick. A fresh restart waits for the back-off (0.2 s), a Python start with imports (~0.5–1 s on
this machine) and the session's connection to the mesh.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills per configuration (20)")
    ap.add_argument("--every", type=float, default=4.0, help="seconds between kills (4)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where benchmarks.md goes (default: docs/ for a full run of 20 kills, "
                         "else nothing is written)")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="bench_takeover_"))
    results = []
    for spares in (1, 0):
        r = measure(spares, args.kills, args.every, 5.0, work)
        results.append(r)
        print(f"spares={spares}: take-over p50/p90/p99/max {stats(r['takeover'])}, "
              f"kill -> back {stats(r['kill_to_back'])}, never out {r['never_out']}, "
              f"never back {r['never_back']}, missed {r['missed']}", flush=True)
    section = render(results, args.every, (load0, os.getloadavg()[0]))
    print("\n" + section)
    out_dir = args.out_dir or (ROOT / "docs" if args.kills >= 20 else None)
    if out_dir is not None:
        replace_section(out_dir / "benchmarks.md", SECTION, section)
        print(f"wrote {out_dir / 'benchmarks.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
