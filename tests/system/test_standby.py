"""Fusion hot standby and the mesh without a single point of failure (docs/architecture.md §7),
with real
processes, real signals and real zenoh on a loopback port of their own.

Reference: docs/architecture.md §7 fault semantics — replicas compute the same posterior from the
same
reports; the plant applies the first valid control per tick; losing the replica whose controls
are applied costs at most one tick; losing the router costs no tick.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port
from pac.core import scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig

pytestmark = pytest.mark.slow
TIMEOUT = 120.0


def collect_controls(dr: DistributedRun, first: dict[int, str] | None = None
                     ) -> dict[str, dict[int, wire.FusionControl]]:
    """Every replica's control per tick, as seen by the run's hub session (and in ``first``
    which replica's arrived first)."""
    seen: dict[str, dict[int, wire.FusionControl]] = defaultdict(dict)
    lock = threading.Lock()

    def on_control(key: str, payload: bytes) -> None:  # zenoh thread: bookkeeping only
        c = wire.try_decode(wire.decode_fusion_control, payload, None, run=dr.cfg.run_id)
        if c is not None:
            with lock:
                seen[c.fid].setdefault(c.k, c)
                if first is not None:
                    first.setdefault(c.k, c.fid)

    assert dr.bus is not None
    dr.bus.subscribe(wire.fusion_controls_expr(dr.cfg.vehicle), on_control)
    return seen


def test_replicas_agree_exactly_in_fault_free_lockstep(tmp_path: Path) -> None:
    sc = scenario.load("sim2").with_duration(40.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=None, fusion=2,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        seen = collect_controls(dr)
        assert dr.wait(timeout=TIMEOUT) == 0
    sim = dr.result()
    a, b = seen["a"], seen["b"]
    common = sorted(set(a) & set(b))
    assert len(common) >= sc.steps - 2  # the hub may miss the first tick or two at start
    for k in common:
        assert a[k].posterior == b[k].posterior, k  # bit-identical
        assert a[k].u == b[k].u and a[k].x == b[k].x
    assert set(sim["applied_fid"]) <= {"a", "b"}


@pytest.mark.serial
def test_killing_the_applied_replica_costs_at_most_one_tick(tmp_path: Path) -> None:
    """Real time at 10 Hz (the plant's default deadline: 0.9 tick): SIGKILL the replica
    whose control was applied last; the standby's controls carry on. Judged over the ticks
    around the kill (a loaded CI machine can miss a real-time tick anywhere else too)."""
    sc = scenario.load("sim1").with_duration(6.0)  # the kill at ~tick 23, 35 ticks after it
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=1.0, fusion=2,
                    fusion_deadline=0.05, endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        assert dr.supervisor is not None
        assert dr.wait_tick(20, timeout=TIMEOUT)
        # Kill the replica whose control for the latest complete tick arrived first (the one
        # the plant, next to the hub on loopback, applied).
        first: dict[int, str] = {}
        collect_controls(dr, first)
        assert dr.wait_tick(dr.tick + 3, timeout=TIMEOUT)
        victim = first[max(first)]
        dr.apply_fault(Fault(f"fusion-{victim}", "kill-for-good", 0.0), dr.tick)
        assert dr.wait(timeout=TIMEOUT) == 0
    sim = dr.result()
    loop = sim.summary["loop"]
    sent = loop["faults"][0]["sent_monotonic"]
    k = int(np.searchsorted(sim["published_monotonic"], sent)) - 1  # the tick in flight
    assert sim["missed"][k - 1:k + 10].sum() <= 1, np.flatnonzero(sim["missed"])
    after = sim["published_monotonic"] > sent + 0.2
    other = "b" if victim == "a" else "a"
    assert set(sim["applied_fid"][after]) == {other}
    had = ~sim["missed"]  # a missed tick has no posterior (NaN)
    np.testing.assert_allclose(sim["posterior"][0, had].sum(axis=1), 1.0, atol=1e-9)


@pytest.mark.serial
def test_killing_the_router_at_10_hz_costs_no_tick(tmp_path: Path) -> None:
    """A `pac router` holds the endpoint; the loop's links are direct (docs/architecture.md
    §9), so no tick crosses it. Real time at 10 Hz: SIGKILL the router at 3 s (the
    supervisor restarts it): 0 missed ticks, every worker in every tick's posterior, and a
    client of the endpoint sees the plant's progress again after the restart."""
    sc = scenario.load("sim1").with_duration(8.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=1.0, router=True,
                    faults=(Fault("router", "kill", 3.0),),
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    back = threading.Event()
    with DistributedRun(cfg) as dr:
        assert dr.wait_tick(0, timeout=TIMEOUT)
        with ZenohBus(client_config(cfg.endpoint)) as observer:
            def on_progress(_key: str, payload: bytes) -> None:  # zenoh thread: an event only
                m = wire.try_decode(wire.decode_measurement, payload, None, run=cfg.run_id)
                if m is not None and m.k > 3.0 / sc.dt + 10:  # a second after the kill
                    back.set()

            observer.subscribe(wire.progress_key(cfg.vehicle), on_progress)
            assert dr.wait(timeout=TIMEOUT) == 0
    sim = dr.result()
    loop = sim.summary["loop"]
    assert [f["target"] for f in loop["faults"]] == ["router"]
    assert loop["ticks"] == sc.steps and loop["missed_ticks"] == 0
    assert sim["alive"].all()
    assert back.is_set()


@pytest.mark.serial
def test_both_replicas_stopped_the_missed_ticks_are_gaps(tmp_path: Path) -> None:
    """SIGSTOP both fusion replicas for 2 s of wall time (80 ticks of the plant's clock at 4x),
    then SIGCONT: the plant holds its control over the missed ticks, and its record shows
    gaps there, not zeros — NaN x_hat and posterior, alive False, u held, missed True (in
    runs.npz as written). The estimate-based metrics leave those ticks out and say so, so the
    eq. (10) MSE stays comparable with the in-process engine on the same seed (reference:
    ``simulate(sc, mc=1, seed)``; with zeros instead of gaps the MSE would be 35.7
    against 0.027)."""
    import os
    import signal

    from pac.engine.simulate import simulate

    sc = scenario.load("sim1").with_duration(30.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", seed=6, speed=4.0, fusion=2,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        assert dr.supervisor is not None
        assert dr.wait_tick(40, timeout=TIMEOUT)
        pids = [dr.supervisor.pid(f"fusion-{fid}") for fid in cfg.fusion_ids]
        assert all(pids), pids
        stopped: list[int] = []
        try:
            for pid in pids:
                assert pid is not None
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
            k_stop = dr.tick
            assert dr.wait_tick(k_stop + 80, timeout=TIMEOUT)  # 2 s of wall time at 40 ticks/s
        finally:
            for pid in stopped:
                os.kill(pid, signal.SIGCONT)
        assert dr.wait(timeout=TIMEOUT) == 0
    sim = dr.result()
    with np.load(tmp_path / "run" / "runs.npz") as f:
        saved = {k: f[k] for k in ("x_hat", "posterior", "alive", "u", "missed")}
    missed = saved["missed"]
    assert missed[k_stop + 5:k_stop + 75].all(), np.flatnonzero(missed)  # the stop
    assert np.isnan(saved["x_hat"][0, missed]).all()
    assert np.isnan(saved["posterior"][0, missed]).all()
    assert not saved["alive"][missed].any()
    held = np.flatnonzero(missed)
    # the held u is the previous tick's (0 before the first: a busy machine can miss tick 0)
    previous = np.concatenate([[0.0], saved["u"][0]])[held]
    np.testing.assert_array_equal(saved["u"][0, held], previous)
    assert np.isfinite(saved["x_hat"][0, ~missed]).all()
    # a tick with a control sums to 1, but a fallback (no report made it: its posterior is
    # empty, 0; e.g. the tick fusion closes at once on SIGCONT because a newer one is in)
    fused = ~missed & ~sim["fallback"]
    np.testing.assert_allclose(saved["posterior"][0, fused].sum(axis=1), 1.0, atol=1e-9)
    assert (saved["posterior"][0, ~missed & sim["fallback"]] == 0).all()

    s = sim.summary
    n_missed = int(missed.sum())
    assert s["loop"]["missed_ticks"] == n_missed
    assert s["ticks_without_control"] == n_missed
    assert s["skipped_ticks"]["heading_estimate_mse_deg2"] == n_missed
    assert s["skipped_ticks"]["control_rms_error_vs_known_J_V"] == n_missed
    assert sum(seg["skipped_ticks"] for seg in s["segments"]) == n_missed
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False).summary
    ratio = s["heading_estimate_mse_deg2"] / ref["heading_estimate_mse_deg2"]
    as_zeros = np.mean((sim["x_true"][0, :, 0] - np.nan_to_num(sim["x_hat"][0, :, 0])) ** 2)
    print(f"\nmissed {n_missed} ticks; eq. (10) MSE {s['heading_estimate_mse_deg2']:.4g} vs "
          f"{ref['heading_estimate_mse_deg2']:.4g} in process (x{ratio:.3g}; {as_zeros:.4g} if the "
          f"gaps were zeros); control rms {s['control_rms_error_vs_known_J_V']:.4g} vs "
          f"{ref['control_rms_error_vs_known_J_V']:.4g}")
    assert ratio < 3.0, ratio
