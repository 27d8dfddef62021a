"""How long a SIGKILLed worker is out of the fused control, seen from outside the loop.

    .venv/bin/python bench/bench_takeover.py            # 20 kills with a spare, 20 without (~4 min)
    .venv/bin/python bench/bench_takeover.py --kills 4  # a quick look, prints only
    .venv/bin/python bench/bench_takeover.py --kills 1 --every 2 --out-dir DIR  # the shortest

A ``pac run`` of sim1 in real time (speed 1: 10 Hz ticks, fusion deadline 50 ms) with one worker
SIGKILLed every ``--every`` seconds (j1, j2, j3, j4 in turn). An observer — its own zenoh session
on the run's mesh, like ``pac monitor`` — records every fusion control with its arrival time.
For each kill: *out* is the first control whose alive set lacks the victim, *back* the first
control after it that has it again; the take-over time is back − out (wall clock, as an
operator sees it), and kill → back is printed beside it. The same faults run twice in this process:
with one spare (``--spares 1``, the default of ``pac run``) and with none (a fresh restart after
the supervisor's back-off) — the baseline. A full run rewrites the section "## Spare take-over"
of ``docs/benchmarks.md`` (its text: ``bench/templates/takeover.md``).

Every process is started by ``pac.deploy.run.DistributedRun`` and ended by its supervisor (by pid);
the observer's session is closed; the port comes from ``pac.bus.free_tcp_port``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port
from pac.core import scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig

TARGET_P50_S, TARGET_P99_S = 0.3, 0.6
OUT_WINDOW_S = 1.0  # a victim not out of the fused control within this of its kill never was


@dataclass(frozen=True)
class Kill:
    wid: str
    sent: float  # monotonic time of the SIGKILL
    out: float | None  # arrival of the first control without the victim (None: never out)
    back: float | None  # arrival of the first control after ``out`` with it again
    ticks_out: int | None


@dataclass(frozen=True)
class Takeover:
    """One configuration's kills."""

    spares: int
    kills: list[Kill]
    missed: int
    restarts: dict[str, int]  # by process

    @property
    def takeover(self) -> np.ndarray:
        """back − out of every kill that came back [s]."""
        return np.array([k.back - k.out for k in self.kills
                         if k.back is not None and k.out is not None])

    @property
    def kill_to_back(self) -> np.ndarray:
        return np.array([k.back - k.sent for k in self.kills if k.back is not None])

    @property
    def never_out(self) -> int:
        return sum(k.out is None for k in self.kills)

    @property
    def never_back(self) -> int:
        return sum(k.out is not None and k.back is None for k in self.kills)


def measure(spares: int, kills: int, every: float, first: float, work: Path) -> Takeover:
    sc = scenario.load("sim1")
    ids = sc.hypothesis_ids
    faults = tuple(Fault(f"worker-{ids[i % len(ids)]}", "kill", first + every * i)
                   for i in range(kills))
    sc = sc.with_duration(first + every * kills + 3.0)
    cfg = RunConfig(scenario=sc, out=work / f"spares{spares}", speed=1.0, spares=spares,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", faults=faults)
    seen: list[tuple[float, int, frozenset[str]]] = []
    with DistributedRun(cfg) as dr:
        observer = ZenohBus(client_config(cfg.endpoint))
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
    out: list[Kill] = []
    for f in dr.faults_done:
        wid = f["target"].removeprefix("worker-")
        after = [s for s in seen if s[0] > f["sent_monotonic"]]
        # out within OUT_WINDOW_S of the kill, or never: the spare reported in time (a later
        # exclusion is another kill's)
        gone = next((s for s in after if wid not in s[2]
                     and s[0] - f["sent_monotonic"] <= OUT_WINDOW_S), None)
        back = None if gone is None else next(
            (s for s in after if s[0] > gone[0] and wid in s[2]), None)
        out.append(Kill(wid=wid, sent=f["sent_monotonic"],
                        out=None if gone is None else gone[0],
                        back=None if back is None else back[0],
                        ticks_out=None if gone is None or back is None else back[1] - gone[1]))
    loop = sim.summary["loop"]
    return Takeover(spares=spares, kills=out, missed=int(loop["missed_ticks"]),
                    restarts={k: int(v) for k, v in loop["restarts"].items()})


def stats(a: np.ndarray) -> str:
    """``p50 / p90 / p99 / max ms``."""
    if a.size == 0:
        return "n/a"
    s = report.spread(a)
    return " / ".join(f"{s[k] * 1e3:.0f}" for k in ("p50", "p90", "p99", "max")) + " ms"


def render(results: list[Takeover], every: float, load: tuple[float, float],
           info: dict[str, str]) -> str:
    """The section "## Spare take-over"."""
    spare = next(r for r in results if r.spares)
    base = next(r for r in results if not r.spares)
    p50 = report.percentile(spare.takeover, 50) if spare.takeover.size else np.inf
    p99 = report.percentile(spare.takeover, 99) if spare.takeover.size else np.inf
    ratio = report.ratio(report.percentile(base.takeover, 50),
                         report.percentile(spare.takeover, 50))
    rows = [["1 spare" if r.spares else "no spare (fresh restart)", str(len(r.kills)),
             stats(r.takeover), stats(r.kill_to_back), f"{r.never_out} / {r.never_back}",
             str(r.missed)] for r in results]
    return report.render_template(
        "takeover.md", every=f"{every:g}", window=f"{OUT_WINDOW_S:g}",
        load_start=f"{load[0]:.2f}", load_end=f"{load[1]:.2f}", nproc=info["nproc"],
        table=report.table(["workers", "kills", "take-over p50 / p90 / p99 / max",
                            "kill → back p50 / p90 / p99 / max", "never out / never back",
                            "missed ticks"], rows),
        verdict=report.verdict(p50 <= TARGET_P50_S and p99 <= TARGET_P99_S),
        p50=f"{p50 * 1e3:.0f} ms", p99=f"{p99 * 1e3:.0f} ms", ratio=f"{ratio:.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills per configuration (20)")
    ap.add_argument("--every", type=float, default=4.0, help="seconds between kills (4)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where benchmarks.md goes (default: docs/ for a full run of 20 kills, "
                         "else nothing is written)")
    args = ap.parse_args(argv)
    load0 = report.load1()
    work = Path(tempfile.mkdtemp(prefix="bench_takeover_"))
    results = []
    for spares in (1, 0):
        r = measure(spares, args.kills, args.every, 5.0, work)
        results.append(r)
        print(f"spares={spares}: take-over p50/p90/p99/max {stats(r.takeover)}, "
              f"kill -> back {stats(r.kill_to_back)}, never out {r.never_out}, "
              f"never back {r.never_back}, missed {r.missed}", flush=True)
    section = render(results, args.every, (load0, report.load1()), report.machine_info())
    print()
    report.publish(section, args.out_dir or (report.DOCS if args.kills >= 20 else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
