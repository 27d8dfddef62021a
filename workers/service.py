"""The worker service: one hypothesis filter as its own process (paper §III, Fig. 1).

On each measurement it filters z(k) with the control the plant applied and publishes its
report (ℓ_i, u_i, x̂_i, P_i) on ``pac/<vehicle>/worker/<wid>/report``; a liveliness token
``pac/<vehicle>/alive/worker/<wid>`` says it is up. After a gap in ticks — a restart, a stop
(SIGSTOP), a partition — it takes the fused state from the fusion services' ``state``
queryable and resynchronizes; the fusion then lets it back in at the probability floor.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pac import wire
from pac.bus import Bus, BusConfig, ZenohBus
from pac.scenario import Scenario
from workers.hypothesis import HypothesisFilter

log = logging.getLogger("pac.worker")


@dataclass(frozen=True)
class WorkerConfig:
    scenario: Scenario
    wid: str
    run: str
    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    handoff_timeout: float = 0.25  # bound on the fused-state query [s]


@dataclass
class WorkerStats:
    reports: int = 0
    handoffs: int = 0
    skipped: int = 0


class Worker:
    """The service around a :class:`HypothesisFilter`, on any :class:`Bus`."""

    def __init__(self, cfg: WorkerConfig, bus: Bus) -> None:
        by_id = {h.id: h for h in cfg.scenario.hypotheses}
        if cfg.wid not in by_id:
            raise ValueError(
                f"--id {cfg.wid!r}: not a hypothesis of scenario {cfg.scenario.name!r} "
                f"(ids: {sorted(by_id)})"
            )
        self.cfg, self.bus = cfg, bus
        self.filter = HypothesisFilter(cfg.scenario, by_id[cfg.wid])
        self.rejects = wire.RejectCounter()
        self.stats = WorkerStats()
        self.report_key = wire.worker_report_key(cfg.vehicle, cfg.wid)

    def on_measurement(self, m: wire.Measurement) -> wire.WorkerReport | None:
        """Filter one measurement (resynchronizing first if needed) and publish the report."""
        if self.filter.k is not None and m.k <= self.filter.k:
            self.stats.skipped += 1  # stale or duplicate
            return None

        if not self.filter.can_step(m.k):
            self.resync(m.k)
        if not self.filter.can_step(m.k):
            self.stats.skipped += 1
            return None
        out = self.filter.step(m.k, m.z, m.u_applied, m.psi_cmd)
        report = wire.WorkerReport(
            run=self.cfg.run, k=m.k, wid=self.cfg.wid, theta=self.filter.theta,
            loglik=out.loglik, u=out.u, x=_vec(out.x),
            P=tuple(_vec(r) for r in 0.5 * (out.P + out.P.T)),  # type: ignore[arg-type]
        )
        self.bus.publish(self.report_key, report.encode())
        self.stats.reports += 1
        return report

    def plausible(self, m: wire.Measurement) -> bool:
        """False (and counted) for a far-future tick: not a tick of this loop."""
        if self.filter.k is not None and m.k > self.filter.k + wire.MAX_TICK_JUMP:
            self.rejects.record(wire.WireError(
                f"Measurement.k: {m.k} far ahead of tick {self.filter.k}",
                reason=wire.RejectReason.RANGE))
            return False
        return True

    def resync(self, k: int) -> None:
        """Hand-off: adopt the newest fused state x̂(j|j), P(j|j) of any fusion replica.

        With j = k − 1 the filter can filter tick k at once; with j ≥ k it continues from
        tick j + 1; an older state is no use (the next tick will ask again). A fresh filter
        starts from the prior only at tick 0: a tick number alone never moves it (a forged or
        far-future measurement cannot drag it away from the loop)."""
        replies = self.bus.get(wire.fusion_states_expr(self.cfg.vehicle),
                               timeout=self.cfg.handoff_timeout)
        states = [s for s in (wire.try_decode(wire.decode_fusion_state, p, self.rejects,
                                              run=self.cfg.run) for p in replies) if s]
        if not states:
            return
        st = max(states, key=lambda s: s.k)
        if k - 1 <= st.k <= k + wire.MAX_TICK_JUMP:
            self.filter.hand_off(st.k, np.array(st.x), np.array(st.P))
            self.stats.handoffs += 1
            log.info("%s: hand-off from fusion %s at tick %d", self.cfg.wid, st.fid, st.k)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def main(cfg: WorkerConfig, stop: threading.Event,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """Run until ``stop`` is set. Returns the exit code."""
    with bus_factory(cfg.bus) as bus:
        worker = Worker(cfg, bus)
        with bus.subscribe_queue(wire.measurement_key(cfg.vehicle)) as measurements:
            bus.declare_token(wire.alive_key(cfg.vehicle, wire.ROLE_WORKER, cfg.wid))
            log.info("worker %s (J=%g, C=%g) up, run %s", cfg.wid, worker.filter.hypothesis.J,
                     worker.filter.hypothesis.C, cfg.run)
            while not stop.is_set():
                first = measurements.get(timeout=0.1)
                if first is None:
                    continue
                # After a stall only the newest measurement matters; the gap is handed off.
                batch = [first, *measurements.drain()]
                decoded = [wire.try_decode(wire.decode_measurement, s.payload, worker.rejects,
                                           run=cfg.run) for s in batch]
                valid = [m for m in decoded if m is not None and worker.plausible(m)]
                steppable = [m for m in valid if worker.filter.can_step(m.k)]
                if steppable or valid:
                    worker.on_measurement(max(steppable or valid, key=lambda m: m.k))
        log.info("worker %s stopping: %d reports, %d hand-offs, %d rejected", cfg.wid,
                 worker.stats.reports, worker.stats.handoffs, worker.rejects.total)
    return 0
