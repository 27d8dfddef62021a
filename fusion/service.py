"""The fusion service: the posterior over whichever workers are alive, and the control.

It collects the workers' reports for tick k until every worker whose liveliness token is
present has reported, or until its deadline (measured from the first sign of tick k: the
measurement or a report), then fuses (``fusion.core``) and publishes the control on
``pac/<vehicle>/fusion/<fid>/control``. A killed worker's token vanishes, so fusion stops
waiting for it at once; a stopped or cut-off one is excluded by the deadline. It serves its
latest fused state on the ``fusion/<fid>/state`` queryable for workers' hand-offs. Several
replicas can run side by side (hot standby): they compute the same posterior from the same
reports, and the plant applies the first valid control per tick.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from fusion.core import FusionCore
from pac import wire
from pac.bus import Bus, BusConfig, EventQueue, ZenohBus
from pac.scenario import Scenario

log = logging.getLogger("pac.fusion")


@dataclass(frozen=True)
class FusionConfig:
    scenario: Scenario
    fid: str
    run: str
    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    deadline: float = 0.5  # wait for the live workers' reports of a tick at most this long [s]
    startup_wait: float = 5.0  # before announcing itself, wait this long to see every worker


@dataclass
class FusionStats:
    ticks: int = 0
    fallbacks: int = 0
    late: int = 0
    deadline_hits: int = 0
    excluded: dict[str, int] = field(default_factory=dict)


class Fusion:
    """Event handling and tick bookkeeping around :class:`FusionCore`, on any :class:`Bus`.

    Ticks are fused in order, each when every live worker has reported or at its own deadline
    (counted from the first sign of that tick), never early because a later tick began: two
    replicas then fuse the same reports and keep identical posteriors. Only the plant's
    measurements make a tick real; a report ahead of them waits (bounded) and never opens one.
    """

    MAX_PENDING_TICKS = 256

    def __init__(self, cfg: FusionConfig, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        self.core = FusionCore(cfg.scenario, cfg.fid, cfg.run)
        self.rejects = wire.RejectCounter()
        self.stats = FusionStats()
        self.alive: set[str] = set()
        self.pending: dict[int, dict[str, wire.WorkerReport]] = {}
        self.seen_at: dict[int, float] = {}  # tick -> first sign of it (monotonic)
        self.last_k = -1
        self.measured_k: int | None = None  # newest tick the plant announced
        self._state_payload: bytes | None = None
        self._lock = threading.Lock()
        self._rejected_since = 0
        self.control_key = wire.fusion_control_key(cfg.vehicle, cfg.fid)
        self.known = set(cfg.scenario.hypothesis_ids)

    # -- events (all on the service thread) ------------------------------------------------
    def on_liveliness(self, key: str, up: bool) -> None:
        try:
            role, wid = wire.parse_alive_key(key)
        except wire.WireError:
            return
        if role != wire.ROLE_WORKER or wid not in self.known:
            return
        (self.alive.add if up else self.alive.discard)(wid)

    def on_measurement(self, payload: bytes, now: float) -> None:
        m = wire.try_decode(wire.decode_measurement, payload, self.rejects, run=self.cfg.run)
        if m is None:
            return
        if self.measured_k is not None and m.k > self.measured_k + wire.MAX_TICK_JUMP:
            self._reject(f"Measurement.k: {m.k} far ahead of tick {self.measured_k}")
            return
        self.measured_k = m.k if self.measured_k is None else max(self.measured_k, m.k)
        for k in [m.k, *self.pending]:
            if self.last_k < k <= self.measured_k + 1:
                self.seen_at.setdefault(k, now)

    def on_report(self, key: str, payload: bytes, now: float) -> None:
        rep = wire.try_decode(wire.decode_worker_report, payload, self.rejects, run=self.cfg.run)
        if rep is None:
            return
        try:
            key_wid = wire.wid_from_report_key(key)
        except wire.WireError:
            key_wid = None
        if key_wid != rep.wid or rep.wid not in self.known:
            self._reject(f"WorkerReport.wid: {rep.wid!r} on key {key!r}")
            return
        if rep.k <= self.last_k:
            self.stats.late += 1
            return
        ref = self.measured_k if self.measured_k is not None else self.last_k
        if ref >= 0 and rep.k > ref + wire.MAX_TICK_JUMP:
            self._reject(f"WorkerReport.k: {rep.k} far ahead of tick {ref}")
            return
        self.pending.setdefault(rep.k, {})[rep.wid] = rep  # a duplicate replaces, never adds
        if len(self.pending) > self.MAX_PENDING_TICKS:
            dropped = max(self.pending)
            del self.pending[dropped]
            self._reject(f"WorkerReport.k: {dropped} beyond {self.MAX_PENDING_TICKS} ticks")
        if self.measured_k is not None and rep.k <= self.measured_k + 1:
            self.seen_at.setdefault(rep.k, now)  # a report may overtake its measurement

    def _reject(self, what: str) -> None:
        self.rejects.record(wire.WireError(what, reason=wire.RejectReason.RANGE))

    # -- ticks -----------------------------------------------------------------------------
    def poll(self, now: float) -> wire.FusionControl | None:
        """Fuse the oldest open tick if every live worker has reported or its deadline passed."""
        if not self.seen_at:
            return None
        k = min(self.seen_at)
        got = self.pending.get(k, {})
        complete = bool(got) and self.alive <= set(got)
        if complete or now >= self.seen_at[k] + self.cfg.deadline:
            if not complete:
                self.stats.deadline_hits += 1
            return self.fuse(k)
        return None

    def fuse(self, k: int) -> wire.FusionControl:
        reports = self.pending.pop(k, {})
        for old in [j for j in self.pending if j <= k]:
            del self.pending[old]
        for old in [j for j in self.seen_at if j <= k]:
            del self.seen_at[old]
        rejected_now = self.rejects.total
        fused = self.core.fuse(k, reports, rejected=rejected_now - self._rejected_since,
                               present=self.alive)
        self._rejected_since = rejected_now
        self.last_k = k
        self.stats.ticks += 1
        if fused.control.fallback:
            self.stats.fallbacks += 1
        for wid in fused.control.missing:
            self.stats.excluded[wid] = self.stats.excluded.get(wid, 0) + 1
        self.bus.publish(self.control_key, fused.control.encode())
        if fused.state is not None:
            with self._lock:
                self._state_payload = fused.state.encode()
        return fused.control

    def adopt_peer_state(self, payloads: list[bytes]) -> bool:
        """A (re)starting replica takes the newest fused state of its peers, so that hot
        standbys keep one posterior. Returns True if it adopted one."""
        states = [s for s in (wire.try_decode(wire.decode_fusion_state, p, self.rejects,
                                              run=self.cfg.run) for p in payloads)
                  if s is not None and s.fid != self.cfg.fid]
        if not states or self.last_k >= 0:
            return False
        st = max(states, key=lambda s: s.k)
        self.core.adopt(st)
        self.last_k = st.k
        for old in [j for j in self.seen_at if j <= st.k]:
            del self.seen_at[old]
        log.info("fusion %s: adopted the posterior of replica %s at tick %d", self.cfg.fid,
                 st.fid, st.k)
        return True

    def state_reply(self, selector: str) -> bytes | None:
        """Queryable handler (a zenoh thread): the latest fused state, or no reply."""
        with self._lock:
            return self._state_payload

    def timeout(self, now: float) -> float:
        if not self.seen_at:
            return 0.1
        return max(0.0, min(0.1, self.seen_at[min(self.seen_at)] + self.cfg.deadline - now))


Event = tuple[str, str, bytes | bool]


def main(cfg: FusionConfig, stop: threading.Event,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """Run until ``stop`` is set. Returns the exit code."""
    v = cfg.vehicle
    with bus_factory(cfg.bus) as bus:
        fusion = Fusion(cfg, bus)
        events: EventQueue[Event] = EventQueue(maxsize=65536)
        # Callbacks only enqueue (they run on zenoh threads and must not block).
        bus.subscribe(wire.measurement_key(v), lambda k, p: events.put(("m", k, p)))
        bus.subscribe(wire.worker_reports_expr(v), lambda k, p: events.put(("r", k, p)))
        bus.watch_liveliness(wire.alive_expr(v, wire.ROLE_WORKER),
                             lambda k, up: events.put(("l", k, up)), history=True)
        bus.declare_queryable(wire.fusion_state_key(v, cfg.fid), fusion.state_reply)
        # Announce only once every worker of the bank is seen (or after startup_wait), so that
        # a plant waiting for this token starts on a fusion that knows the whole bank.
        announce_by = time.monotonic() + cfg.startup_wait
        announced = False
        log.info("fusion %s up, run %s, deadline %.3f s", cfg.fid, cfg.run, cfg.deadline)
        while not stop.is_set():
            now = time.monotonic()
            if not announced and (fusion.alive >= fusion.known or now >= announce_by):
                fusion.adopt_peer_state(bus.get(wire.fusion_states_expr(v), timeout=0.25))
                bus.declare_token(wire.alive_key(v, wire.ROLE_FUSION, cfg.fid))
                announced = True
            ev = events.get(timeout=fusion.timeout(now) if announced else 0.05)
            now = time.monotonic()
            # Everything already queued counts before deciding a tick (after a stall, the
            # reports that did arrive are taken, not dropped for a fallback).
            for kind, key, data in ([ev, *events.drain()] if ev is not None else []):
                if kind == "l":
                    fusion.on_liveliness(key, bool(data))
                elif kind == "m":
                    fusion.on_measurement(data, now)  # type: ignore[arg-type]
                else:
                    fusion.on_report(key, data, now)  # type: ignore[arg-type]
            while fusion.poll(now) is not None:  # catch up on every tick that is due
                pass
        log.info("fusion %s stopping: %d ticks, %d deadline hits, %d fallbacks, %d rejected, "
                 "%d late", cfg.fid, fusion.stats.ticks, fusion.stats.deadline_hits,
                 fusion.stats.fallbacks, fusion.rejects.total, fusion.stats.late)
    return 0
