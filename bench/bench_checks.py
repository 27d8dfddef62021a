"""Cost of the robustness checks per message, in this process (docs/protocol.md §4.5, §8.1).

    .venv/bin/python bench/bench_checks.py                  # writes "## Robustness checks" of
                                                            #   docs/benchmarks.md
    .venv/bin/python bench/bench_checks.py --quick          # fewer calls, prints only
    .venv/bin/python bench/bench_checks.py --out-dir DIR    # writes DIR/benchmarks.md instead

For a sim1 WorkerReport of a real filter (``pac.workers.hypothesis``) and a Measurement and a
FusionControl: decoding without the scenario's ranges (the baseline, what the services did
before), with them (``wire.Bounds``), fusion's plausibility check (``pac.fusion.plausibility``:
P against the offline P_i(k|k), the log-likelihood bound, u against −L_i(k)(x̂ − x_ref)), and
the plant's admission of a control. Best of 5 repeats of N calls; ratios against the baseline
measured in the same run. The section's text is ``bench/templates/checks.md``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.bus import BusSample, MemoryNetwork
from pac.core import scenario
from pac.core.bank import hypothesis_sequences
from pac.fusion.plausibility import ReportCheck
from pac.plant.service import Plant, PlantConfig
from pac.runtime import LoopRef
from pac.workers.hypothesis import HypothesisFilter


@dataclass(frozen=True)
class Step:
    what: str
    seconds: float  # per call
    baseline: float  # seconds per call of the plain decode of the same message


def measure(n: int) -> list[Step]:
    """Each step's cost, and the plain decode it is compared with."""
    sc = scenario.load("sim1")
    b = wire.Bounds.for_scenario(sc)
    run = "bench0000000"
    i = 1
    f = HypothesisFilter(sc, sc.hypotheses[i], hypothesis_sequences(sc)[i])
    psi = float(sc.psi_cmd()[0])
    out = f.step(0, 0.3, 0.0, psi)
    for k in range(1, 120):
        out = f.step(k, 0.3 + 0.01 * k, 0.5, psi)
    rep = wire.WorkerReport(run=run, epoch=1, k=119, wid="j2", theta=f.theta,
                            loglik=out.loglik, u=out.u, x=out.x, P=out.P)
    rp = rep.encode()
    check = ReportCheck(sc)
    assert check.problem(rep, psi) is None
    mp = wire.Measurement(run=run, epoch=1,
        k=12, t=1.2, z=1.25, u_applied=-0.5, psi_cmd=10.0).encode()
    c = wire.FusionControl(run=run, epoch=1, k=5, fid="a", u=1.0, posterior={"j1": 0.7, "j2": 0.3},
                           x=(0.1, 0.0, 0.0), alive=("j1", "j2"), missing=("j3", "j4"),
                           fallback=False, rejected=0)
    cp = c.encode()
    plant = Plant(PlantConfig(LoopRef(sc, run, fusion_ids=("a", "b"))), MemoryNetwork().bus())
    sample = BusSample(wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a"), cp)

    dec = wire.decode_worker_report(rp, run=run)
    meas = wire.decode_measurement(mp, run=run)
    ctrl = wire.decode_fusion_control(cp, run=run, fid="a")
    # The decodes vary by ±10 % between repeats on a shared machine, more than a range check
    # costs: the checks are also timed alone, and the totals add them to the plain decode.
    base_rep = report.per_call(lambda: wire.decode_worker_report(rp, run=run), n)
    ranges_rep = report.per_call(lambda: wire.check_bounds(dec, b), n)
    plausible = report.per_call(lambda: check.problem(rep, psi), n)
    base_meas = report.per_call(lambda: wire.decode_measurement(mp, run=run), n)
    ranges_meas = report.per_call(lambda: wire.check_bounds(meas, b), n)
    base_ctrl = report.per_call(lambda: wire.decode_fusion_control(cp, run=run, fid="a"), n)
    ranges_ctrl = report.per_call(lambda: wire.check_bounds(ctrl, b), n)
    admit = report.per_call(lambda: plant.accept(sample, 5), n)
    return [
        Step("decode WorkerReport (baseline: types, finiteness)", base_rep, base_rep),
        Step("+ its ranges (`wire.check_bounds`)", ranges_rep, base_rep),
        Step("+ fusion's plausibility check (P, loglik bound, u)", plausible, base_rep),
        Step("fusion, per report: the checks added", ranges_rep + plausible, base_rep),
        Step("decode Measurement (baseline)", base_meas, base_meas),
        Step("+ its ranges", ranges_meas, base_meas),
        Step("decode FusionControl (baseline)", base_ctrl, base_ctrl),
        Step("+ its ranges", ranges_ctrl, base_ctrl),
        Step("plant: admit a control (decode, key, ranges, replica set, conflict memory)",
             admit, base_ctrl),
    ]


def render(steps: list[Step], n: int, info: dict[str, str]) -> str:
    """The section "## Robustness checks"."""
    rows = [[s.what, f"{s.seconds * 1e6:.2f}", f"{report.ratio(s.seconds, s.baseline):.3f}"]
            for s in steps]
    return report.render_template(
        "checks.md", calls=n, machine=report.machine_line(info, ["numpy"]),
        table=report.table(["step", "µs per call", "× plain decode"], rows, align="lrr"))


def main(argv: list[str] | None = None) -> int:
    ap = report.parser(__doc__)
    args = ap.parse_args(argv)
    n = 500 if args.quick else 5000
    text = render(measure(n), n, report.machine_info())
    report.publish(text, args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
