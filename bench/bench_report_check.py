"""Cost of fusion's exact report check per report, before and after, in this process.

    .venv/bin/python bench/bench_report_check.py               # writes "## Exact report
                                                               #   check" of docs/benchmarks.md
    .venv/bin/python bench/bench_report_check.py --quick       # fewer calls, prints only
    .venv/bin/python bench/bench_report_check.py --out-dir DIR # writes DIR/benchmarks.md

Before: ``ReportCheck.problem`` (the measurement-free rules, what fusion checked of every
report). After: the same plus ``Chains.verify`` against the worker's chain (one candidate
origin), and against a chain plus two fused states (a worker without a verified report of
the previous tick: a restart), and ``Chains.advance`` of a chain whose report was lost. The
section's text is ``bench/templates/report_check.md``.
"""

from __future__ import annotations

import sys

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.core import bank, kalman, lqg, model, scenario
from pac.core.bank import hypothesis_sequences
from pac.fusion.plausibility import Chains, ReportCheck
from pac.workers.hypothesis import HypothesisFilter

K = 119  # the tick of the report checked


def measure(n: int) -> list[tuple[str, float]]:
    sc = scenario.load("sim1")
    run, wid = "bench0000000", "j2"
    i = sc.hypothesis_ids.index(wid)
    f = HypothesisFilter(sc, sc.hypotheses[i], hypothesis_sequences(sc)[i])
    psi = float(sc.psi_cmd()[0])
    ms = [wire.Measurement(run=run, epoch=1, k=k, t=0.1 * k, z=0.3 + 0.01 * k,
                           u_applied=0.0 if k == 0 else 0.5, psi_cmd=psi) for k in range(K + 1)]
    prev = None
    for m in ms:
        prev, out = f.x, f.step(m.k, m.z, m.u_applied, m.psi_cmd)
    rep = wire.WorkerReport(run=run, epoch=1, k=K, wid=wid, theta=f.theta, loglik=out.loglik,
                            u=out.u, x=out.x, P=out.P)
    check = ReportCheck(sc)
    m = ms[K]
    assert prev is not None and check.problem(rep, psi) is None
    chained = Chains(check, sc.hypothesis_ids)
    x_prev = (float(prev[0]), float(prev[1]), float(prev[2]))
    chained.x[wid] = (K - 1, x_prev)
    chained.verified_k[wid] = K - 1
    restart = Chains(check, sc.hypothesis_ids)
    restart.x[wid] = (K - 1, (x_prev[0] + 1.0, x_prev[1], x_prev[2]))  # not the origin
    restart.add_origin(K - 1, (x_prev[0] + 2.0, x_prev[1], x_prev[2]))
    restart.add_origin(K - 1, x_prev)
    assert chained.verify(rep, m, None) is None and restart.verify(rep, m, None) is None
    lost = Chains(check, sc.hypothesis_ids)

    def advance() -> None:
        lost.x[wid] = (K - 1, x_prev)
        lost.advance(K, m, {}, (wid,))

    # the alternative: the worker's numpy step (kalman.step, lqg.control) on the origins
    Phi, G = model.discrete_model(sc.hypotheses[i].J, sc.hypotheses[i].C, sc.T, sc.gain, sc.dt)
    seq, Qd = hypothesis_sequences(sc)[i], bank.noise_covariance(sc)
    origins = np.array([x_prev])

    def numpy_step() -> None:
        x, _, _ = kalman.step(origins, seq.covariance(K - 1), np.array([m.outputs]),
                              m.u_applied, Phi, G, Qd, model.MEASUREMENT_MATRIX,
                              np.array([[sc.R]]))
        lqg.control(x, seq.gain(K), np.array([m.psi_cmd, 0.0, 0.0]))

    before = report.per_call(lambda: check.problem(rep, psi), n)
    exact = report.per_call(lambda: chained.verify(rep, m, check.problem(rep, psi)), n)
    restarted = report.per_call(lambda: restart.verify(rep, m, check.problem(rep, psi)), n)
    carried = report.per_call(advance, n)
    vectorized = report.per_call(numpy_step, n)
    return [
        ("before: measurement-free rules (P, loglik bound, u)", before),
        ("after: + exact check against its chain (1 origin)", exact),
        ("after: + exact check, a restart (chain + 2 fused states)", restarted),
        ("a lost report: its chain carried forward from z(k)", carried),
        ("(the same step in numpy: kalman.step + lqg.control, 1 origin)", before + vectorized),
    ]


def render(steps: list[tuple[str, float]], n: int, info: dict[str, str], load: float) -> str:
    base = steps[0][1]
    rows = [[what, f"{s * 1e6:.2f}", f"{report.ratio(s, base):.2f}"] for what, s in steps]
    per_tick = steps[1][1] * 4
    note = (f"Per tick of sim1's bank of 4 that is {per_tick * 1e6:.0f} µs of fusion's CPU "
            f"(a lockstep tick of the distributed loop takes about 10-30 ms here, "
            f"docs/benchmarks.md \"Distributed loop\"); a bank of 64, "
            f"{steps[1][1] * 64 * 1e3:.2f} ms. The step runs on plain floats "
            f"(`pac.core.chain`): the worker's numpy step on one 3-vector costs "
            f"{report.ratio(steps[-1][1], steps[1][1]):.0f} × as much, all of it numpy's "
            f"per-call overhead (numpy {np.__version__}). Load average {load:.1f} at the "
            f"start (a shared machine: the rows of one run compare, absolute values vary by "
            f"up to 3 × between runs).")
    return report.render_template(
        "report_check.md", calls=n, machine=report.machine_line(info, ["numpy"]),
        table=report.table(["step, per report", "µs per call", "× before"], rows,
                           align="lrr"), note=note)


def main(argv: list[str] | None = None) -> int:
    ap = report.parser(__doc__)
    args = ap.parse_args(argv)
    n = 500 if args.quick else 5000
    load = report.load1()
    text = render(measure(n), n, report.machine_info(), load)
    report.publish(text, args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
