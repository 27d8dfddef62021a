"""Models as data (docs/models.md): the claims of the scenarios of other models over 100 runs,
and what the engine costs per model.

    .venv/bin/python bench/bench_models.py            # 100 runs each: docs/benchmarks.md
    .venv/bin/python bench/bench_models.py --quick    # 5 runs each, prints only

Per scenario (sim1 as the paper's reference, heading-nonlinear, remus-depth and
remus-depth-pitch, the dc_motor example): the state size and number of outputs, the time
until the true hypothesis's mean posterior reaches 0.9, the eq. (4) cost of the adaptive and
nominal controllers over the known-parameter one's, and the wall time of ``pac.simulate``
(best of 3, with the comparison loops; the load average is printed with them).
"""

from __future__ import annotations

import time
from pathlib import Path

import report  # bench/ is on sys.path when run as a script

import pac
from pac.core import scenario

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("sim1", "heading-nonlinear", "remus-depth", "remus-depth-pitch",
             str(REPO / "examples" / "dc_motor" / "dc_motor.toml"))
COLUMNS = ("scenario", "model", "n", "p", "truth", "runs × ticks", "p ≥ 0.9 after [s]",
           "adaptive / known", "nominal / known", "wall [s]")


def row(spec: str, mc: int) -> list[str]:
    sc = scenario.load(spec)
    walls, sim = [], None
    for _ in range(3):
        started = time.perf_counter()
        sim = pac.simulate(sc, mc=mc, seed=0)
        walls.append(time.perf_counter() - started)
    assert sim is not None
    s = sim.summary
    seg = s["segments"][-1]
    cost = s["cost"]
    p90 = seg["time_to_p90_s"]
    return [sc.name, sc.model.factory, str(sc.model.n), str(sc.model.p),
            sc.model.truth or "linear",
            f"{mc} × {sc.steps}", "never" if p90 is None else f"{p90:g}",
            f"{cost['adaptive_over_known_J']:.4f}", f"{cost['nominal_J0_over_known_J']:.4f}",
            f"{min(walls):.2f}"]


def main() -> None:
    args = report.parser(__doc__).parse_args()
    mc = 5 if args.quick else 100
    load_start = report.load1()
    rows = [row(spec, mc) for spec in SCENARIOS]
    load_end = report.load1()
    section = "\n".join([
        "## Models",
        "",
        "Printed by `bench/bench_models.py`: the scenarios of docs/models.md, each over "
        f"{mc} runs (seed 0), with the comparison loops (known parameters, nominal "
        "parameters) on the same noise. \"p ≥ 0.9 after\" is the last truth segment's "
        "`time_to_p90_s`; the costs are eq. (4) means over the runs, as ratios to the "
        "known-parameter controller's on the same vehicle (for heading-nonlinear the known-J "
        "*linear* controller on the nonlinear vehicle). Wall time is the best of 3 "
        f"`pac.simulate` calls; load average {load_start:.1f} at the start, {load_end:.1f} at "
        "the end (a shared machine: the wall times are indicative).",
        "",
        report.table(COLUMNS, rows, align="lllrrrrrrr"),
        "",
        "sim1's arrays through the `auv-heading` factory are the very bits of the engine that "
        "had the model written in (tests/unit/test_models.py); the factory is called once per "
        "distinct θ at the bank's construction, so the loop itself is the same arithmetic.",
    ])
    out_dir = args.out_dir or (None if args.quick else REPO / "docs")
    report.publish(section, out_dir)


if __name__ == "__main__":
    main()
