"""What verifying a moving bank's moves costs (docs/security.md, "Forged bank moves").

    .venv/bin/python bench/bench_bank_verify.py                 # writes "## Moving bank:
                                                                #   verified moves" of
                                                                #   docs/benchmarks.md
    .venv/bin/python bench/bench_bank_verify.py --quick         # fewer calls, prints only
    .venv/bin/python bench/bench_bank_verify.py --out-dir DIR   # DIR/benchmarks.md instead

In one process, nothing on the wire, on the in-process engine's sim3 over 3 s (seed 6: one
move at tick 15): per tick, what ``pac run``'s follower (``pac.deploy.bank.BankFollower``)
does for each of the two replicas' controls (decode, ``MoveVerifier.posterior``) and the
verifier's ``step`` with nothing claimed (the plant does the same, its decode being its own);
per Bank, the claim of the real move and its replay over the dwell's window (``claim`` +
``step``), and a forged one refused at once (an id that exists). Best of 5 repeats of N calls.
"""

from __future__ import annotations

import sys

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.core import moving, scenario
from pac.engine.simulate import simulate

FIDS = ("a", "b")


def measure(n: int) -> tuple[list[tuple[str, float]], int]:
    sc = scenario.load("sim3").with_duration(3.0)
    sim = simulate(sc, mc=1, seed=6, compare=False)
    (m,) = sim.summary["bank"]["moves"]
    move = moving.Move.from_entry(m)
    ids = list(sc.hypothesis_ids)
    post = [dict(zip(ids, map(float, p), strict=True))
            for p in np.asarray(sim["posterior"])[0][:move.k + 1]]
    bounds = wire.Bounds.for_scenario(sc)
    key = wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a")
    payload = wire.FusionControl(run="r1", epoch=1, k=move.k, fid="a", u=0.0,
                                 posterior=post[move.k], x=(0.0, 0.0, 0.0), alive=tuple(ids),
                                 missing=(), fallback=False, rejected=0).encode()

    def filled() -> moving.MoveVerifier:
        v = moving.MoveVerifier(sc.hypotheses, sc.bank, sc.dt, FIDS)
        for k in range(move.k + 1):
            for f in FIDS:
                v.posterior(f, k, post[k])
        return v

    v = filled()
    k_next = iter(range(10**9))

    def per_tick() -> None:
        k = move.k + 1 + next(k_next)
        for f in FIDS:
            c = wire.try_decode_replica(wire.decode_fusion_control, key, payload, None,
                                        run="r1", bounds=bounds, replicas=FIDS)
            assert c is not None
            v.posterior(f, k, c.posterior)
        v.step()

    def real_claim() -> None:
        w = filled()
        w.claim("a", move)
        assert w.step() == [("start", move), ("confirm", move)]

    exists = moving.Move(k=move.k, index=move.index, kind=move.kind, retired=move.retired,
                         added=moving.Slot("j2", 5000.0, 150.0))

    def forged_claim() -> None:
        assert v.claim("a", exists) == "id"

    fill = report.per_call(filled, max(1, n // 20))
    rows = [
        ("per tick: two controls decoded and kept, step with nothing claimed",
         report.per_call(per_tick, n)),
        ("per Bank: the real move claimed, replayed on its 10-tick window, taken",
         report.per_call(real_claim, max(1, n // 20)) - fill),
        ("per Bank: a forged move refused at once (an id that exists)",
         report.per_call(forged_claim, n)),
    ]
    return rows, sc.bank.dwell_ticks(sc.dt)


def render(rows: list[tuple[str, float]], dwell: int, n: int, info: dict[str, str]) -> str:
    lines = [
        "## Moving bank: verified moves",
        "",
        "`bench/bench_bank_verify.py`: what verifying the replicas' bank moves costs "
        "(`pac.core.moving.MoveVerifier`, docs/security.md \"Forged bank moves\"), in one "
        "process, nothing on the wire: sim3's posteriors from the in-process engine (seed 6), "
        f"two replicas, a dwell of {dwell} ticks. Best of 5 × {n} calls (the claim of the "
        "real move: of a twentieth of them, less the filling of the verifier it needs). "
        f"Load average {report.load1():.1f}.",
        "",
        f"Machine: {report.machine_line(info, ['numpy'])}.",
        "",
        "| step | µs per call |",
        "|---|---:|",
    ]
    lines += [f"| {what} | {sec * 1e6:.1f} |" for what, sec in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = report.parser(__doc__)
    args = ap.parse_args(argv)
    n = 200 if args.quick else 2000
    rows, dwell = measure(n)
    report.publish(render(rows, dwell, n, report.machine_info()),
                   args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
