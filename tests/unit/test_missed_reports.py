"""A replica that a worker's reports do not reach for a while recovers it exactly
(docs/protocol.md §8.1, "A worker a replica missed").

Two replicas a and b of one lockstep run on the in-memory bus, driven as their service loops
drive them (measurements, reports, each other's controls; a state query when one asks for a
peer's state). Worker j2 is killed, restarts with a hand-off from a's fused state, and b gets
none of its reports for ``DROPPED`` ticks — more than the restart origins a replica keeps
(``ORIGIN_TICKS``) and the ticks to a quarantine — then gets them again: a client of the
hub whose route to one replica comes up late (tests/system/test_external_worker.py).
"""

from __future__ import annotations

import pytest

from pac import wire
from pac.bus import BusSample, MemoryNetwork
from pac.core import replicas, scenario
from pac.fusion.plausibility import ORIGIN_TICKS
from pac.fusion.service import Fusion, FusionConfig
from pac.runtime import LoopRef
from tests.conftest import ExactWorkers

RUN, V = "r1", wire.DEFAULT_VEHICLE
KILL = 10  # j2's token goes before the measurement of this tick
RESTART = KILL + 2  # its first report after the hand-off (from a's state of RESTART - 1)
DROPPED = ORIGIN_TICKS + Fusion.QUARANTINE_AFTER + 10  # ticks of its reports b does not get
END = RESTART + DROPPED + 15
DEADLINE = 0.5  # fusion's [s]


@pytest.mark.parametrize("b_sees_token", [True, False])
def test_a_replica_that_missed_a_workers_reports_re_adopts_its_chain_and_agrees(
        b_sees_token: bool) -> None:
    """Reference: replica a, which got every report; b sees j2's new token (then it waits
    its deadline once, for the worker whose token came back), or, its route late too, not.
    From the tick after the restart on, b publishes no
    control without j2 (a peer fused it: b's own would disagree); once j2's reports reach b
    again, b checks them exactly against the chain it adopted from a's state (never
    implausible, never quarantined) and its controls agree with a's (docs/protocol.md §3.1,
    ``replicas.agree``) on every tick; the worker killed is not waited for by either replica
    (both had fused it)."""
    sc = scenario.load("sim1", 6.0)
    net = MemoryNetwork()
    controls: dict[str, dict[int, wire.FusionControl]] = {"a": {}, "b": {}}
    payloads: list[tuple[str, bytes]] = []

    def on_control(key: str, payload: bytes) -> None:
        c = wire.decode_fusion_control(payload)
        controls[c.fid][c.k] = c
        payloads.append((key, payload))

    net.bus().subscribe(wire.fusion_controls_expr(V), on_control)
    rep = {fid: Fusion(FusionConfig(LoopRef(sc, RUN, fusion_ids=("a", "b")), fid=fid,
                                    deadline=DEADLINE, state_queries_per_s=1e6),
                         net.bus())
           for fid in ("a", "b")}
    a, b = rep["a"], rep["b"]
    for f in (a, b):
        for w in sc.hypothesis_ids:
            f.on_liveliness(wire.alive_key(V, "worker", w), True)
    workers = ExactWorkers(sc, sc.hypotheses[0].J, u=lambda k: 0.1 * (k % 7) - 0.3, run=RUN)
    token = wire.alive_key(V, "worker", "j2")

    def controls_delivered() -> None:  # each replica hears both replicas' controls
        while payloads:
            key, payload = payloads.pop(0)
            for f in (a, b):
                f.on_peer_control(key, payload)

    def step(f: Fusion, now: float) -> None:  # one turn of fusion.service.main's loop
        if f.adopt_pending or f.readopt_pending:
            reply = a.state_reply("q")
            f.adopt_peer_state([] if reply is None else
                               [BusSample(wire.fusion_state_key(V, "a"), reply)], now)
        while f.seen_at and f.poll(now) is not None:
            pass

    for k in range(END):
        now = 2.0 * DEADLINE * k
        if k == KILL:
            for f in (a, b):
                f.on_liveliness(token, False)
        if k == RESTART:
            workers.hand_off("j2", k - 1, controls["a"][k - 1].x)
            for f in (a, b) if b_sees_token else (a,):
                f.on_liveliness(token, True)
        m = workers.measurement(k).encode()
        for f in (a, b):
            f.on_measurement(m, now)
        for w in sc.hypothesis_ids:
            if w == "j2" and KILL <= k < RESTART:
                continue  # dead
            payload = workers.report(w, k).encode()
            key = wire.worker_report_key(V, w)
            a.on_report(key, payload, now)
            if not (w == "j2" and RESTART <= k < RESTART + DROPPED):
                b.on_report(key, payload, now)
        step(b, now)  # b first: it has every report it awaits, or waits for a's control
        if k == KILL:
            assert k in controls["b"], "b waited for the killed worker"
        step(a, now)
        controls_delivered()
        step(b, now)
        controls_delivered()
        step(b, now + DEADLINE)  # its deadline passes before the next measurement
        controls_delivered()
        assert k in controls["a"], k
    assert all("j2" in controls["a"][k].alive for k in range(RESTART, END))
    assert all("j2" in c.alive for k, c in controls["b"].items() if k > RESTART)
    back = RESTART + DROPPED
    for k in range(back, END):
        ca, cb = controls["a"][k], controls["b"].get(k)
        assert cb is not None, f"b sent no control of tick {k}"
        assert replicas.agree(ca.u, ca.fallback, cb.u, cb.fallback), (k, ca.u, cb.u)
        assert set(cb.alive) == set(ca.alive), k
    assert b.stats.implausible == {} and not b.quarantined, b.rejects.last
    assert a.stats.implausible == {} and a.stats.missed == 0
    assert b.stats.readopted == 0  # a resync is not a stall's re-adoption
