"""What the clock's evidence costs a worker per tick (docs/protocol.md §8.1, "Evidence").

    .venv/bin/python bench/bench_evidence.py            # prints the numbers of
                                                        #   docs/benchmarks.md, "Clock evidence"
    .venv/bin/python bench/bench_evidence.py --quick    # fewer calls

Per tick a worker now also hears the replicas' controls (two in the bundled runs): it decodes
each (``wire.try_decode_replica``: run, epoch, ranges, admission) and keeps it
(``TickClock.heard_control``), and its clock's ``observe`` takes the measurement's
``u_applied``. Measured against what a tick cost the clock before: ``observe`` of the next
tick alone, and the decoding of the tick's measurement. Best of 5 repeats of N calls, this
process.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from pac import wire
from pac.core import model, scenario
from pac.wire.ticks import TickClock


def best_us(make: Callable[[], Callable[[int], None]], n: int, repeats: int = 5) -> float:
    """Best mean time of ``fn(i)`` over ``repeats`` runs of ``n`` calls, each run with a fresh
    ``fn = make()`` [µs]."""
    best = float("inf")
    for _ in range(repeats):
        fn = make()
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    n = 2_000 if ap.parse_args().quick else 50_000
    sc = scenario.load("sim1")
    bounds = wire.Bounds.for_scenario(sc)
    run, epoch, fids = "r", 7, ("a", "b")
    ids = sc.hypothesis_ids
    post = {w: 1.0 / len(ids) for w in ids}
    controls = [[(wire.fusion_control_key(wire.DEFAULT_VEHICLE, f), wire.FusionControl(
        run=run, epoch=epoch, k=k, fid=f, u=0.01 * k, posterior=post, x=(1.0, 0.0, 0.0),
        alive=ids, missing=(), fallback=False, rejected=0).encode())
        for f in fids] for k in range(n)]
    measurements = [wire.Measurement(run=run, epoch=epoch, k=k, t=0.1 * k, z=0.0,
                                     u_applied=0.01 * (k - 1) if k else 0.0,
                                     psi_cmd=10.0).encode() for k in range(n)]
    decoded = [wire.decode_measurement(p) for p in measurements]

    def measurement() -> Callable[[int], None]:
        return lambda i: wire.decode_measurement(measurements[i], run=run, bounds=bounds) and None

    def observe_before() -> Callable[[int], None]:
        clock = TickClock()
        return lambda i: clock.observe(decoded[i].k, epoch, 0.0) and None

    def with_evidence() -> Callable[[int], None]:
        clock = TickClock()

        def tick(i: int) -> None:
            for key, payload in controls[i]:
                c = wire.try_decode_replica(wire.decode_fusion_control, key, payload, None,
                                            run=run, bounds=bounds, replicas=fids, epoch=epoch)
                if c is not None:
                    clock.heard_control(c.k, float(model.saturate(c.u, sc.u_max)))
            m = decoded[i]
            assert clock.observe(m.k, m.epoch, 0.0, m.u_applied)
        return tick

    t_meas = best_us(measurement, n)
    t_before = best_us(observe_before, n)
    t_after = best_us(with_evidence, n)
    print(f"sim1, {len(fids)} replicas, {n} ticks, best of 5, this process:")
    print(f"  decode the tick's measurement (ranges)      {t_meas:8.2f} us")
    print(f"  clock.observe before (next tick)            {t_before:8.2f} us")
    print(f"  with evidence: 2 controls heard + observe   {t_after:8.2f} us "
          f"(+{t_after - t_before:.2f} us per tick, {t_after / t_meas:.1f}x a measurement)")


if __name__ == "__main__":
    main()
