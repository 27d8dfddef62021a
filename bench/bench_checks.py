"""Cost of the robustness checks per message, in this process (docs/protocol.md §4.5, §8.1).

    .venv/bin/python bench/bench_checks.py          # writes "## Robustness checks" of
                                                    #   docs/benchmarks.md
    .venv/bin/python bench/bench_checks.py --quick  # fewer calls, prints only

For a sim1 WorkerReport of a real filter (``pac.workers.hypothesis``) and a Measurement and a
FusionControl: decoding without the scenario's ranges (the baseline, what the services did
before), with them (``wire.Bounds``), fusion's plausibility check (``pac.fusion.plausibility``:
P against the offline P_i(k|k), the log-likelihood bound, u against −L_i(k)(x̂ − x_ref)), and
the plant's admission of a control. Best of 5 repeats of N calls; ratios against the baseline
measured in the same run.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from docsection import replace_section  # bench/ is on sys.path when run as a script

from pac import wire
from pac.bus import BusSample, MemoryNetwork
from pac.core import scenario
from pac.core.bank import hypothesis_sequences
from pac.fusion.plausibility import ReportCheck
from pac.plant.service import Plant, PlantConfig
from pac.runtime import LoopRef
from pac.workers.hypothesis import HypothesisFilter

HEADING = "## Robustness checks"


def best_us(fn: Callable[[], Any], n: int, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def measure(n: int) -> list[tuple[str, float, float]]:
    """(what, µs per call, ratio to the plain decode of that message)."""
    sc = scenario.load("sim1")
    b = wire.Bounds.for_scenario(sc)
    run = "bench0000000"
    i = 1
    f = HypothesisFilter(sc, sc.hypotheses[i], hypothesis_sequences(sc)[i])
    psi = float(sc.psi_cmd()[0])
    out = f.step(0, 0.3, 0.0, psi)
    for k in range(1, 120):
        out = f.step(k, 0.3 + 0.01 * k, 0.5, psi)
    P = 0.5 * (out.P + out.P.T)
    rep = wire.WorkerReport(run=run, k=119, wid="j2", theta=f.theta, loglik=out.loglik,
                            u=out.u, x=(float(out.x[0]), float(out.x[1]), float(out.x[2])),
                            P=tuple(tuple(float(v) for v in r) for r in P))  # type: ignore[arg-type]
    rp = rep.encode()
    check = ReportCheck(sc)
    assert check.problem(rep, psi) is None
    mp = wire.Measurement(run=run, k=12, t=1.2, z=1.25, u_applied=-0.5, psi_cmd=10.0).encode()
    c = wire.FusionControl(run=run, k=5, fid="a", u=1.0, posterior={"j1": 0.7, "j2": 0.3},
                           x=(0.1, 0.0, 0.0), alive=("j1", "j2"), missing=("j3", "j4"),
                           fallback=False)
    cp = c.encode()
    plant = Plant(PlantConfig(LoopRef(sc, run, fusion_ids=("a", "b"))), MemoryNetwork().bus())
    sample = BusSample(wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a"), cp)

    dec = wire.decode_worker_report(rp, run=run)
    meas = wire.decode_measurement(mp, run=run)
    ctrl = wire.decode_fusion_control(cp, run=run, fid="a")
    # The decodes vary by ±10 % between repeats on a shared machine, more than a range check
    # costs: the checks are also timed alone, and the totals add them to the plain decode.
    base_rep = best_us(lambda: wire.decode_worker_report(rp, run=run), n)
    ranges_rep = best_us(lambda: wire.check_bounds(dec, b), n)
    plausible = best_us(lambda: check.problem(rep, psi), n)
    base_meas = best_us(lambda: wire.decode_measurement(mp, run=run), n)
    ranges_meas = best_us(lambda: wire.check_bounds(meas, b), n)
    base_ctrl = best_us(lambda: wire.decode_fusion_control(cp, run=run, fid="a"), n)
    ranges_ctrl = best_us(lambda: wire.check_bounds(ctrl, b), n)
    admit = best_us(lambda: plant.accept(sample, 5), n)
    return [
        ("decode WorkerReport (baseline: types, finiteness)", base_rep, 1.0),
        ("+ its ranges (`wire.check_bounds`)", ranges_rep, ranges_rep / base_rep),
        ("+ fusion's plausibility check (P, loglik bound, u)", plausible, plausible / base_rep),
        ("fusion, per report: the checks added", ranges_rep + plausible,
         (ranges_rep + plausible) / base_rep),
        ("decode Measurement (baseline)", base_meas, 1.0),
        ("+ its ranges", ranges_meas, ranges_meas / base_meas),
        ("decode FusionControl (baseline)", base_ctrl, 1.0),
        ("+ its ranges", ranges_ctrl, ranges_ctrl / base_ctrl),
        ("plant: admit a control (decode, key, ranges, replica set, conflict memory)", admit,
         admit / base_ctrl),
    ]


def render(rows: list[tuple[str, float, float]], n: int) -> str:
    lines = [HEADING, "",
             "`bench/bench_checks.py`: what the robustness checks (docs/protocol.md §4.5, §8.1)",
             "cost per message, in one process, nothing on the wire. Best of 5 × "
             f"{n} calls; the ratio is against the plain decode of the same message measured in "
             "the same run. The checks are timed alone as well: a decode varies by about 10 % "
             "between repeats on this shared machine, more than a range check costs.", "",
             f"Machine: {platform.machine()}, Python {platform.python_version()}, numpy "
             f"{np.__version__}.", "",
             "| step | µs per call | × plain decode |", "|---|---:|---:|"]
    lines += [f"| {w} | {t:.2f} | {r:.3f} |" for w, t, r in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls; print only")
    args = ap.parse_args(argv)
    n = 500 if args.quick else 5000
    rows = measure(n)
    text = render(rows, n)
    print(text)
    if not args.quick:
        replace_section(Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md",
                        HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
