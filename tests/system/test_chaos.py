"""Half a minute of chaos (``pac.deploy.chaos``, ``pac chaos``): random workers SIGKILLed, hung
(SIGSTOP/SIGCONT) and cut off (SIGSTOP past the link lease, an emulated partition) at seeded
random times on a real-time loop (sim2 at 2x: 60 s of scenario, 600 ticks, J's four-fold change
at 30 s inside it; fusion deadline 40 ms, below the 50 ms tick as ``pac run`` requires; plant
deadline 1 s). Seed 3's schedule over 30 s of wall time is the first three faults of its
minute, one of each kind (a partition of 7.5 s at 5.2 s, a kill at 7.4 s, a stop of 0.74 s at
15.2 s); the minute's four others repeat those kinds.

Reference: the fault-free in-process engine for the same seed (``pac.engine.simulate.simulate``,
``mc=1``); fault semantics are docs/architecture.md §7's. Bounds were set from measured runs of
the minute (seed 3 four times, seed 4 once, on the 2-core CI machine at load average 2-24: 0
missed ticks, heading rms ratio 1.005-1.021, rejoin after a kill 0.9-1.4 s and 8.9 s at load
24, after a SIGCONT <= 0.14 s, <= 4 worker-ticks excluded outside a fault; measured at 4x with
a 100 ms fusion deadline, which ``pac run`` now refuses) with a wide margin, since the loop
runs in real time on a shared machine. docs/benchmarks.md "Chaos soak" has a 10-minute run.
The configuration checks (``ChaosConfig``, no loop) are tests/unit/test_chaos_config.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pac.bus import free_tcp_port
from pac.deploy import chaos

SEED = 3
RMS_RATIO_MAX = 1.15  # chaos / fault-free heading rms error (measured 1.005-1.021)
REJOIN_S_MAX = {"kill": 20.0, "stop": 5.0, "partition": 5.0}  # measured: kill 0.9-8.9 s
#   (a restart imports numpy and zenoh: slow on a loaded machine), SIGCONT <= 0.14 s
EXCLUDED_WITHIN_TICKS = 3  # a faulted worker leaves the posterior within 3 ticks (measured 1)
SPURIOUS_FRACTION_MAX = 0.02  # worker-ticks excluded outside every fault (measured <= 4)


@pytest.mark.serial
@pytest.mark.slow
def test_half_a_minute_of_chaos(tmp_path: Path) -> None:
    cfg = chaos.ChaosConfig(scenario="sim2", minutes=0.5, seed=SEED, out=tmp_path / "chaos",
                            endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    plan = chaos.plan_faults(cfg, ["j1", "j2", "j3", "j4"])
    assert {f.kind for f in plan} == set(chaos.KINDS)  # the seeded schedule has every kind
    result = chaos.run(cfg)
    r = result.report
    print("\n" + "\n".join(chaos.describe(r)))
    assert json.loads((cfg.out / chaos.REPORT_NAME).read_text()) == json.loads(json.dumps(r))

    # no crash, every process ended (cleanly, by the supervisor's SIGTERM)
    procs = r["processes"]
    assert procs["all_ended"], procs
    assert all(code == 0 for code in procs["returncodes"].values()), procs["returncodes"]
    assert procs["tracebacks_in_logs"] == 0
    assert not r["unexpected_restarts"], r["unexpected_restarts"]  # restarts == kills

    # the loop ran every tick, each with a control: a tick is missed only if neither replica
    # publishes within the plant's 1 s deadline, and the faults hit workers only
    assert r["ticks"] == r["ticks_expected"] == cfg.duration_s / 0.1
    assert r["missed_ticks"] == 0
    assert r["fallback_ticks"] == 0  # at most 2 of 4 workers faulted at once

    # every fault applied as planned, each worker left and came back
    applied = r["faults"]["applied"]
    assert all(applied[k] >= 1 for k in chaos.KINDS), applied
    assert sum(applied.values()) + r["faults"]["skipped"] == len(plan)
    for o in r["faults"]["list"]:
        if o["excluded_from"] is None:  # the spare reported in the killed worker's name in time
            assert o["kind"] == "kill", o
            continue
        assert o["excluded_from"] - o["tick"] <= EXCLUDED_WITHIN_TICKS, o
        assert o["rejoin_latency_s"] is not None and 0 <= o["rejoin_latency_s"] <= \
            REJOIN_S_MAX[o["kind"]], o
    assert r["rejoins"]["count"] + r["rejoins"]["never_excluded"] >= len(r["faults"]["list"])
    assert r["exclusions"]["outside_faults"] <= SPURIOUS_FRACTION_MAX * r["ticks"] * 4

    # the posterior stays a distribution; killed workers are out of it while gone
    had = ~np.asarray(result.sim["missed"], dtype=bool)  # a missed tick has no posterior: NaN
    post = result.sim["posterior"][0][had]
    np.testing.assert_allclose(post.sum(axis=1), 1.0, atol=1e-9)
    alive = np.asarray(result.sim["alive"], dtype=bool)[had]
    assert (post[~alive] == 0).all()
    assert r["posterior"]["max_row_sum_error"] <= 1e-9

    # control quality against the fault-free engine on the same noise
    h = r["heading_rms_deg"]
    assert h["ratio"] <= RMS_RATIO_MAX, h
    assert np.abs(result.sim["x_true"][0, :, 0]).max() < 15.0  # ±10° commands, no divergence
