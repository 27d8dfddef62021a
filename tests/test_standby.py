"""Fusion hot standby and the mesh without a single point of failure (DESIGN §7), with real
processes, real signals and real zenoh on a loopback port of their own.

Reference: DESIGN §7 fault semantics — replicas compute the same posterior from the same
reports; the plant applies the first valid control per tick; losing the replica whose controls
are applied costs at most one tick; losing a router does not stop the loop.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from pac import scenario, wire
from pac.bus import free_tcp_port
from pac.run import DistributedRun, Fault, RunConfig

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
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", lockstep=True, fusion=2,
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


def test_killing_the_applied_replica_costs_at_most_one_tick(tmp_path: Path) -> None:
    """Real time at 10 Hz (the plant's default deadline: 0.9 tick): SIGKILL the replica
    whose control was applied last; the standby's controls carry on. Judged over the ticks
    around the kill (a loaded CI machine can miss a real-time tick anywhere else too)."""
    sc = scenario.load("sim1").with_duration(12.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=1.0, fusion=2,
                    fusion_deadline=0.05, endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        assert dr.supervisor is not None
        assert dr.wait_tick(40, timeout=TIMEOUT)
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


def test_losing_the_router_does_not_stop_the_loop(tmp_path: Path) -> None:
    """A `pac router` holds the endpoint; every process also listens on a port of its own and
    meets the others by gossip. SIGKILL the router for good: the loop goes on."""
    sc = scenario.load("sim1").with_duration(20.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=1.0, fusion_deadline=0.05,
                    router=True,
                    faults=(Fault("router", "kill-for-good", 5.0),),
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        assert dr.wait(timeout=TIMEOUT) == 0
    sim = dr.result()
    loop = sim.summary["loop"]
    assert loop["faults"] and loop["faults"][0]["target"] == "router"
    assert loop["ticks"] == sc.steps
    assert loop["missed_ticks"] == 0
    assert sim["alive"][-20:].all()  # every worker still in the posterior at the end
