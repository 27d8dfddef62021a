"""The fusion service: the posterior over whichever workers are alive, and the control.

It collects the workers' reports for tick k until every worker whose liveliness token is
present has reported, or until its deadline (measured from the plant's measurement of tick k:
only a measurement opens a tick), then fuses (``pac.fusion.core``) and publishes the control on
``pac/<vehicle>/fusion/<fid>/control``. A killed worker's token vanishes, so fusion stops
waiting for it at once; a stopped or cut-off one is excluded by the deadline. It serves its
latest fused state on the ``fusion/<fid>/state`` queryable for workers' hand-offs. Several
replicas can run side by side (hot standby): they compute the same posterior from the same
reports, and the plant applies the first valid control per tick.

What it accepts (docs/protocol.md): fields within the scenario's ranges (``wire.Bounds``);
ticks by the plant's clock (``pac.wire.ticks``: a jump ahead counts once the next measurement
confirms it; reports more than ``REPORT_LOOKAHEAD`` ticks ahead of it are not kept); reports
that are the output of the worker's filter (``pac.fusion.plausibility``: the offline rules
as a report arrives, then the exact check against the worker's chain as soon as z(k) and the
chain of tick k − 1 are known — a forged report beside the real one costs the real worker
nothing, and junk sent ahead of its measurement never evicts the real report). A worker
with no plausible report for ``QUARANTINE_AFTER`` ticks in a row is quarantined — out of the
bank, not waited for — until it reports plausibly again, and then re-enters at the floor. A
worker whose token is up but that has sent no report of the ``SILENT_AFTER`` ticks before
(a duplicate token left behind by another session, a worker that cannot reach this replica,
one whose reports start after a hand-off ahead of this replica) is not waited for until it
reports such a tick, even late. It watches the tokens of the bank's ids only,
each on its own key (:meth:`Fusion.watch_tokens`): a flood of tokens of other ids reaches none
of its queues.

A replica of a run with other replicas (``fusion_ids``) that finds itself behind — its loop
did not run for ``STALL_S`` of wall time (stopped, or starved), ticks it never fused were
skipped, or the plant's clock is more than ``BEHIND_TICKS`` ahead of the tick it is about to
fuse — re-adopts the newest state of another replica of the run before it fuses or publishes
again (docs/protocol.md §8.1, "Replica
re-adoption"), so that it never publishes a control from a stale posterior; the times it did
go in every control (``readopted``).

A moving bank (docs/protocol.md §6.9): the replica publishes its :class:`wire.Bank` on
``fusion/<fid>/bank`` at the start and after every move; from the tick after a move it admits
the newcomer's reports (of its slot's θ only) and drops the retired one's. In lockstep it holds
the control of the move's tick until the newcomer's token is up (at most
``wire.NEWCOMER_WAIT_S``), so that the newcomer hands off from the state of that tick. In the
security profile a worker's keys name its slot (``s<index>``, :meth:`Fusion.worker_of_key`):
a report on a slot's key counts only for the hypothesis that slot holds now.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from pac import wire
from pac.bus import (
    Bus,
    BusConfig,
    BusSample,
    EventQueue,
    Handle,
    LivelinessCallback,
    ZenohBus,
    security,
)
from pac.core import model, moving
from pac.fusion.core import FusionCore
from pac.fusion.plausibility import Chains, ReportCheck
from pac.runtime import (
    LoopRef,
    RateLimitedLog,
    freeze_heap,
    option,
    plant_token_key,
    positive_float,
    run_ended,
    stats_option,
    write_stats,
)
from pac.wire.ticks import MAX_GAP, TickClock

log = logging.getLogger("pac.fusion")


#: A moving bank's Bank is published on every move and repeated every this many ticks.
BANK_REPEAT_TICKS: Final = 10

#: Fusion's wait for a tick's reports in lockstep when none is given [s]. A live worker's report
#: is waited for until then, so it exceeds any stall of a loaded machine (on two busy cores a
#: report can come 0.1 s late: a shorter wait excludes a live worker and the run leaves the
#: engine's trajectory); a healthy loop never waits for it, a stopped worker costs it per tick.
LOCKSTEP_REPORTS_DEADLINE: Final = 1.0

#: A gap this long [s of wall time] between two turns of the service's loop, beyond the wait
#: it asked for, means the replica did not run (SIGSTOP, a starved machine): it re-adopts.
STALL_S: Final = 1.0
#: The plant's clock this many ticks ahead of the tick a replica is about to fuse means the
#: loop went on without it: it re-adopts.
BEHIND_TICKS: Final = 16
#: A replica that fell behind asks its peers for their state for this long [s] before it goes
#: on with its own: more than the link lease (2 s) and a reconnection (≤ 1 s), since a replica
#: stopped past the lease finds its links closed and needs them back first.
READOPT_FOR_S: Final = 3.5
#: A replica re-adopting asks its peers at most this often [s] (their state queryable takes
#: 50 queries a second from everyone).
READOPT_PERIOD_S: Final = 0.05
#: After a re-adoption, ticks on which the whole bank is awaited (up to the deadline): a
#: replica that was stopped heard nobody lately, so the rule "awaited if heard from in the
#: last ticks" would let the first report in complete a tick.
READOPT_FULL_TICKS: Final = 10


def default_deadline(period: float | None) -> float:
    """Fusion's deadline unless told: :data:`LOCKSTEP_REPORTS_DEADLINE` in lockstep (``period``
    None), half the tick period in real time (below it, as real time requires:
    docs/deploy.md §5)."""
    return LOCKSTEP_REPORTS_DEADLINE if period is None else 0.5 * period


def deadline_error(deadline: float | None, dt: float, speed: float | None) -> str | None:
    """Why fusion's ``deadline`` [s] is refused, or None: in real time (``speed`` given) it must
    be below the tick period dt / speed, since a replica that may take a period or more per
    tick falls behind the plant after a burst (docs/deploy.md §5). Lockstep has no period."""
    if speed is None or deadline is None or deadline < dt / speed:
        return None
    return (f"in real time it must be below the tick period dt / speed = {dt:g} / {speed:g} = "
            f"{dt / speed:g} s")


@dataclass(frozen=True)
class FusionConfig:
    """A replica's config; each field with its ``pac fusion`` option
    (:func:`pac.runtime.option`: the flag, its help and default written once, here)."""

    loop: LoopRef
    fid: str = option(help="replica id, e.g. a", flag="--id", metavar="FID", first=True)
    #: wait for the live workers' reports of a tick at most this long [s]; None:
    #: default_deadline
    deadline: float | None = option(
        None, f"wait for the live workers' reports of a tick at most this long (default: "
              f"half of dt / speed in real time, below which it must be; "
              f"{LOCKSTEP_REPORTS_DEADLINE:g} s with --lockstep)",
        metavar="SECONDS", parse=positive_float)
    startup_wait: float = option(
        5.0, "wait this long to see every worker before announcing (default %(default)g)",
        metavar="SECONDS", parse=positive_float)
    #: the plant's pace: real time x speed (None: lockstep)
    speed: float | None = option(
        None, "the plant runs in real time, X times faster than dt: a tick still open when a "
              "newer measurement is in is closed at once (fusion never falls behind)",
        kind="pace", lockstep_help="the plant runs in lockstep: a tick waits for its reports "
                                   "until the deadline")
    state_queries_per_s: float = 50.0  # replies of the state queryable, at most
    #: at exit, write its refusals by reason here (``pac.runtime.write_stats``; pac run's
    #: summary, docs/outputs.md "loop")
    stats: Path | None = stats_option()

    @property
    def realtime(self) -> bool:
        """Close an open tick at once when a newer measurement is in."""
        return self.speed is not None

    @property
    def tick_deadline(self) -> float:
        period = None if self.speed is None else self.loop.scenario.dt / self.speed
        return self.deadline if self.deadline is not None else default_deadline(period)

    def session(self) -> BusConfig:
        return self.loop.session(security.fusion_identity(self.fid))


@dataclass
class FusionStats:
    ticks: int = 0
    batches: int = 0  # batches of reports decoded (docs/protocol.md §6.3.1)
    evicted: int = 0  # unverified reports pushed out by newer ones of the same worker and tick
    fallbacks: int = 0
    late: int = 0
    deadline_hits: int = 0
    closed_early: int = 0  # real time: closed at once because a newer measurement was in
    silent: int = 0  # ... of those, with no report while workers were up: no control sent
    missed: int = 0  # closed when a peer's control fused a worker whose report this one lacked
    readopted: int = 0  # peer states re-adopted after falling behind
    excluded: dict[str, int] = field(default_factory=dict)
    implausible: dict[str, int] = field(default_factory=dict)


class Fusion:
    """Event handling and tick bookkeeping around :class:`FusionCore`, on any :class:`Bus`.

    Ticks are fused in order, each when every awaited worker has reported or at its own
    deadline (counted from the plant's measurement of that tick), never early because a later
    tick began — except in real time, where a tick still open when a newer measurement is in
    is closed at once with what it has (fusion never falls behind). In lockstep two replicas
    thus fuse the same reports and keep identical posteriors. Only the plant's measurements
    open a tick; a report that overtakes its measurement is kept (none more than a few ticks
    ahead) and verified once the measurement is in.
    """

    #: Unverified reports kept per worker and tick, the newest (a report that arrives before
    #: its tick can be checked exactly: junk sent ahead of the measurement is pushed out by
    #: the real report, which exists only after it). Junk can also come after the real
    #: report, while the real one waits for a measurement it overtook (a replica behind by a
    #: tick, or a babbler that hears the measurements late through the hub): it takes that
    #: many to push the real one out (docs/security.md, "Babbling and junk"). At most
    #: REPORT_LOOKAHEAD × N × MAX_CANDIDATES reports are kept (about 10 MB at N = 128).
    MAX_CANDIDATES = 32
    #: Reports further ahead of the plant's clock are not kept. Not 1: in lockstep a worker's
    #: report of tick k+1 can reach a replica before the plant's measurement of tick k does
    #: (by 2 ticks, when they come on different links), and both replicas must fuse the same
    #: reports.
    REPORT_LOOKAHEAD = 8
    QUARANTINE_AFTER = 3  # ticks in a row with only implausible reports
    SILENT_AFTER = 2  # ticks in a row without any report while the token is up

    def __init__(self, cfg: FusionConfig, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        sc = cfg.loop.scenario
        self.core = FusionCore(sc, cfg.fid, cfg.loop.run_id)
        self.check = ReportCheck(sc)
        self.chains = Chains(self.check, sc.hypothesis_ids)
        self.bounds = wire.Bounds.for_scenario(sc)
        self.clock = TickClock()
        self.rejects = wire.RejectCounter()
        #: the plant's measurements refused (also in ``rejects``): the summary's
        #: ``refused_measurements`` (docs/outputs.md)
        self.refused_measurements = wire.RejectCounter(also=self.rejects)
        self.stats = FusionStats()
        self.alive: set[str] = set()
        #: a worker's keys name its slot (``s<index>``, a moving bank in the security
        #: profile): the slot tokens up, each standing for the slot's occupant
        self.slot_keys = cfg.loop.slot_keys
        self.slot_tokens: set[str] = set()
        self.token_up_at: dict[str, int] = {}  # wid -> tick its token (re)appeared
        #: tick -> the workers that reported it (even late, even ahead of this replica)
        self.reported_at: dict[int, set[str]] = {}
        self.streak: dict[str, int] = {}  # wid -> ticks in a row with only implausible reports
        self.quarantined: set[str] = set()
        self.pending: dict[int, dict[str, list[wire.WorkerReport]]] = {}  # not yet checkable
        self.verified: dict[int, dict[str, wire.WorkerReport]] = {}  # the worker's output
        self.refused: dict[int, set[str]] = {}  # workers with an implausible report of the tick
        self.seen_at: dict[int, float] = {}  # tick -> its measurement's arrival (monotonic)
        self.meas: dict[int, wire.Measurement] = {}  # tick -> the plant's measurement
        self.chains.measurements = self.meas
        self.last_k = -1
        self.adopt_pending = False  # a fresh replica joined a running loop: adopt a peer
        self.adopt_tried = False
        #: fell behind (stopped, skipped ticks, far behind the clock): re-adopt a peer's
        #: state before fusing again
        self.readopt_pending = False
        self.readopt_until = 0.0  # ... asking its peers until then [monotonic s]
        self.stalled_until = 0.0  # no fallback until then, after a stall [monotonic s]
        self.readopted_now = False  # this episode adopted a peer's state already (following)
        self.behind = False  # the behind condition was seen (re-armed once caught up)
        self.full_until = -1  # after a re-adoption: the whole bank awaited up to this tick
        #: a peer fused a worker whose report of the tick this replica lacked: re-adopt a
        #: peer's state (its posterior and the workers' chains) before publishing again
        self.resync = False
        #: tick -> the workers the run's other replicas fused (their controls' ``alive``)
        self.peer_alive: dict[int, set[str]] = {}
        #: tick -> the workers this replica fused (published or not)
        self.own_alive: dict[int, set[str]] = {}
        #: the run's other replicas, whose state a replica that fell behind re-adopts
        self.peers = set(cfg.loop.fusion_ids or ()) - {cfg.fid}
        self._state_payload: bytes | None = None
        self._lock = threading.Lock()
        self._rejected_since = 0
        self._query_budget, self._query_t = cfg.state_queries_per_s, time.monotonic()
        self.control_key = wire.fusion_control_key(cfg.loop.vehicle, cfg.fid)
        self.control_pub = bus.declare_publisher(self.control_key)  # every tick (protocol §10)
        self.ready_key = wire.ready_key(cfg.loop.vehicle, wire.ROLE_FUSION, cfg.fid)
        self.known = set(sc.hypothesis_ids)  # the bank's ids (a moving bank's slots)
        self.retired: set[str] = set()  # a moving bank's retired ids: their reports dropped
        #: the liveliness watchers, one per id of the bank (:meth:`watch_tokens`)
        self.token_watchers: dict[str, Handle] = {}
        self._on_token: LivelinessCallback | None = None
        self.bank_key = wire.fusion_bank_key(cfg.loop.vehicle, cfg.fid)
        #: lockstep: the control of a move's tick, held until the newcomer's token is up:
        #: (control, payload, newcomer id, give up at [monotonic s])
        self.held: tuple[wire.FusionControl, bytes, str, float] | None = None
        self.bank_from: tuple[int, moving.Move | None] = (0, None)  # the last Bank published
        self.heard: set[str] = set()  # workers whose readiness answers reached this replica
        self.probe_epoch: int | None = None  # the epoch of the plant's last probe
        self.ratelog = RateLimitedLog(log)
        #: a control as the plant applies it (docs/protocol.md §3): the clock's evidence
        self.actuate: Callable[[float], float] = lambda u: float(model.saturate(u, sc.u_max))

    @property
    def measured_k(self) -> int | None:
        """The newest tick of the plant's clock."""
        return self.clock.k

    def worker_of_key(self, key_id: str) -> str | None:
        """The worker a key id of a worker's key speaks for: the id itself, or where keys
        name slots the hypothesis the bank holds in that slot now (None: no such slot). A
        slot's certificate thus speaks only for its slot's occupant (docs/security.md §12)."""
        if not self.slot_keys:
            return key_id
        i = wire.slot_index(key_id)
        slots = self.core.bank.slots
        return slots[i].id if i is not None and i < len(slots) else None

    def _slot_occupants_alive(self) -> None:
        """Where keys name slots: the workers alive are the occupants of the slots whose token
        is up (a newcomer takes its slot's token over from the worker it replaces)."""
        if self.slot_keys:
            self.alive = {w for w in map(self.worker_of_key, self.slot_tokens) if w is not None}

    def watch_tokens(self, on_token: LivelinessCallback | None = None) -> None:
        """Watch the liveliness token of each id of the bank, and of no other key: a token
        of another id reaches no callback and no queue of this replica (docs/protocol.md §7).
        A moving bank's newcomer is watched from the move that adds it (before its worker is
        started), a retired id no longer; where keys name slots, each slot's token for good.
        ``on_token`` (once, first) is the callback; it must only enqueue (zenoh threads)."""
        if on_token is not None:
            self._on_token = on_token
        if self._on_token is None:
            return
        v = self.cfg.loop.vehicle
        keys = (set(wire.worker_key_ids(self.core.ids, True)) if self.slot_keys
                else self.known)
        for wid in sorted(keys - self.token_watchers.keys()):
            self.token_watchers[wid] = self.bus.watch_liveliness(
                wire.alive_key(v, wire.ROLE_WORKER, wid), self._on_token, history=True)
        for wid in sorted(self.token_watchers.keys() - keys):
            self.token_watchers.pop(wid).close()

    # -- events (all on the service thread) ------------------------------------------------
    def on_liveliness(self, key: str, up: bool) -> None:
        try:
            role, key_id = wire.parse_alive_key(key)
        except wire.WireError:
            return
        wid = self.worker_of_key(key_id) if role == wire.ROLE_WORKER else None
        if self.slot_keys and wid is not None:
            (self.slot_tokens.add if up else self.slot_tokens.discard)(key_id)
        if wid is None or wid not in self.known:
            return  # ids outside the bank (a retired one) are nobody this replica waits for
        if up:
            self.alive.add(wid)
            self.token_up_at[wid] = max(self.last_k, 0)
        else:
            self.alive.discard(wid)
            self.chains.token_lost(wid)  # whoever comes back in its name may hand off

    def on_measurement(self, payload: bytes, now: float) -> None:
        m = wire.try_decode(wire.decode_measurement, payload, self.refused_measurements,
                            run=self.cfg.loop.run_id, bounds=self.bounds)
        if m is None:
            return
        held = self.clock.epoch
        if not self.clock.observe(m.k, m.epoch, now, m.u_applied):
            if self.clock.refusal is not None:
                self._reject(f"Measurement (epoch {m.epoch}, k {m.k}): does not continue from "
                             f"epoch {self.clock.epoch}, tick {self.clock.k}", self.clock.refusal,
                             self.refused_measurements)
                return
            if m.k in self.meas or m.k <= self.last_k:
                return  # a duplicate, or a tick already fused
            # else a recent tick overtaken by the next one (another route): still its tick
        elif held is not None and m.epoch != held:
            self.new_epoch()
        elif self.clock.k is not None and self.clock.k <= self.last_k:
            self.last_k = self.clock.k - 1  # a confirmed jump back: the plant's clock is here
        self.core.epoch = m.epoch
        k = m.k
        self.meas[k] = m
        for old in [j for j in self.meas if j < k - MAX_GAP]:
            del self.meas[old]
        for old in [j for j in self.reported_at if j < k - MAX_GAP]:
            del self.reported_at[old]
        now_k = self.clock.k
        assert now_k is not None
        for d in (self.pending, self.verified, self.refused):
            for old in [j for j in d if j > now_k + self.REPORT_LOOKAHEAD]:
                del d[old]  # a confirmed jump back
        for old in [j for j in self.reported_at if j > now_k + self.REPORT_LOOKAHEAD]:
            del self.reported_at[old]
        if self.last_k < 0 and now_k > 0 and not self.adopt_tried:
            self.adopt_pending = self.adopt_tried = True
        if k > self.last_k:
            self.seen_at.setdefault(k, now)  # the deadline starts at the measurement
            self._verify_pending(k)
            self._promote(k)

    def new_epoch(self) -> None:
        """The plant started again (a new epoch, docs/protocol.md §4.3): a fresh vehicle, so
        the previous epoch's ticks, reports, posterior and bank are dropped and this replica
        fuses the new epoch as a fresh one (liveliness is kept)."""
        sc = self.cfg.loop.scenario
        log.info("fusion %s: the plant's epoch is now %s (from tick %s)", self.cfg.fid,
                 self.clock.epoch, self.clock.k)
        self.core = FusionCore(sc, self.cfg.fid, self.cfg.loop.run_id)
        self.check = ReportCheck(sc)
        self.chains = Chains(self.check, sc.hypothesis_ids)
        self.chains.measurements = self.meas
        self.known, self.retired = set(sc.hypothesis_ids), set()
        for d in (self.pending, self.verified, self.refused, self.seen_at, self.meas,
                  self.reported_at, self.peer_alive, self.own_alive):
            d.clear()
        self.resync = False
        self.streak.clear()
        self.quarantined.clear()
        self._slot_occupants_alive()
        self.token_up_at = dict.fromkeys(self.alive, 0)
        self.last_k, self.held, self.bank_from = -1, None, (0, None)
        self.adopt_pending = self.adopt_tried = False
        with self._lock:
            self._state_payload = None

    def on_worker_ready(self, key: str, payload: bytes) -> None:
        """A worker's answer to the plant's probe: its reports can reach this replica."""
        try:
            parsed = wire.parse_key(key)
        except wire.WireError as exc:
            self.rejects.record(exc)
            return
        ready = wire.try_decode(wire.decode_ready, payload, self.rejects, run=self.cfg.loop.run_id,
                                role=parsed.role, id=parsed.id, epoch=self.probe_epoch)
        if ready is None or ready.role != wire.ROLE_WORKER:
            return
        wid = self.worker_of_key(ready.id)
        if self.slot_keys and ready.wid != wid:
            return  # not the slot's occupant (the worker a newcomer replaces, or a forgery)
        if wid in self.known:
            self.heard.add(wid)

    def on_probe(self, payload: bytes) -> None:
        """Answer the plant's probe with the workers heard so far."""
        probe = wire.try_decode(wire.decode_probe, payload, self.rejects, run=self.cfg.loop.run_id)
        if probe is not None:
            self.probe_epoch = probe.epoch
            self.bus.publish(self.ready_key, wire.Ready(
                run=self.cfg.loop.run_id, epoch=probe.epoch, n=probe.n, role=wire.ROLE_FUSION,
                id=self.cfg.fid, heard=self.heard_key_ids()).encode())

    def heard_key_ids(self) -> tuple[str, ...]:
        """The key ids of the workers heard (the ids the plant's start gate counts)."""
        if not self.slot_keys:
            return tuple(sorted(self.heard))
        return tuple(sorted(wire.slot_key_id(i) for i, slot in enumerate(self.core.bank.slots)
                            if slot.id in self.heard))

    def on_report(self, key: str, payload: bytes, now: float) -> None:
        """A worker's report on its own key ``worker/<wid>/report``."""
        rep = wire.try_decode(wire.decode_worker_report, payload, self.rejects,
                              run=self.cfg.loop.run_id, bounds=self.bounds)
        if rep is None:
            return
        try:
            key_wid = self.worker_of_key(wire.wid_from_report_key(key))
        except wire.WireError:
            key_wid = None
        self._take(rep, key_wid, key)

    def on_batch(self, key: str, payload: bytes, now: float) -> None:
        """A worker process's batch of reports (``worker/<id>/reports``, docs/protocol.md
        §6.3.1): decoded and its key parsed once, then each entry taken as a report of its
        own that arrived on its wid's key — run, range, bank, θ, tick, plausibility and
        the exact check each on its own, each refusal counted —, so an entry at fault costs
        the others nothing. Refused whole in the security profile, whose identities name
        one hypothesis each and whose access control grants no one the key."""
        if self.cfg.loop.secure is not None:
            self._reject(f"WorkerReports on key {key!r}: batches are not used in the security "
                         f"profile", wire.RejectReason.ADMISSION)
            return
        try:
            key_id = wire.id_from_batch_key(key)
        except wire.WireError as exc:
            self.rejects.record(exc)
            return
        batch = wire.try_decode(wire.decode_worker_reports, payload, self.rejects, id=key_id)
        if batch is None:
            return
        self.stats.batches += 1
        run, bounds = self.cfg.loop.run_id, self.bounds
        for rep in batch.reports:
            try:  # what decode_worker_report checks of a report alone
                wire.check_decoded(rep, run, None, bounds)
            except wire.WireError as exc:
                self.rejects.record(exc)
                continue
            self._take(rep, rep.wid, key)

    def _take(self, rep: wire.WorkerReport, key_wid: str | None, key: str) -> None:
        """Admit a decoded, in-range report that arrived on ``key`` (whose worker is
        ``key_wid``): the bank's, its θ, a tick in reach, the offline rules; then the exact
        check at once if its tick is checkable, else kept as a candidate (docs/protocol.md
        §8.1)."""
        if self.clock.epoch is not None and rep.epoch != self.clock.epoch:
            self._reject(f"WorkerReport.epoch: {rep.epoch} is not the plant's epoch "
                         f"{self.clock.epoch}", wire.RejectReason.EPOCH)
            return
        if rep.wid in self.retired and (key_wid == rep.wid or self.slot_keys):
            return  # a retired worker's last reports, until it is gone
        if self.slot_keys and key_wid != rep.wid:
            self._reject(f"WorkerReport.wid: {rep.wid!r} on key {key!r}, whose slot holds "
                         f"{key_wid!r}", wire.RejectReason.MISMATCH)
            return
        if key_wid != rep.wid or rep.wid not in self.known:
            self._reject(f"WorkerReport.wid: {rep.wid!r} on key {key!r}")
            return
        if not self.core.theta_matches(rep.wid, rep.theta):
            self._reject(f"WorkerReport.theta: {dict(rep.theta)!r} is not the θ of slot "
                         f"{rep.wid!r} of the bank", wire.RejectReason.MISMATCH)
            return
        ref = -1 if self.clock.k is None else self.clock.k
        if rep.k > ref + self.REPORT_LOOKAHEAD:
            self._reject(f"WorkerReport.k: {rep.k} more than {self.REPORT_LOOKAHEAD} ticks "
                         f"ahead of the plant's tick {ref}", wire.RejectReason.TICK)
            return
        if rep.k >= ref - MAX_GAP:
            self.reported_at.setdefault(rep.k, set()).add(rep.wid)
        if rep.k <= self.last_k:
            self.stats.late += 1
            return
        if rep.wid in self.verified.get(rep.k, {}):
            return  # its tick has the worker's output already (a copy, or a forgery after it)
        m = self.meas.get(rep.k)
        why = self.check.problem(rep, None if m is None else m.psi_cmd)
        if why is not None:  # the offline rules: before it takes a slot
            self._implausible(rep, why)
            return
        if self.checkable(rep.k):
            self._admit(rep, offline_checked=True)  # with ψ_cmd(k): m is in
            return
        if self._follows_verified(rep):
            return
        candidates = self.pending.setdefault(rep.k, {}).setdefault(rep.wid, [])
        if len(candidates) >= self.MAX_CANDIDATES:
            candidates.pop(0)  # the oldest: the real report comes after its measurement
            self.stats.evicted += 1
        candidates.append(rep)

    def checkable(self, k: int) -> bool:
        """Whether a report of tick k can be checked exactly now: its measurement is in and
        every chain holds tick k − 1 (this replica fused it)."""
        return k == self.last_k + 1 and k in self.meas

    def _follows_verified(self, rep: wire.WorkerReport) -> bool:
        """Verify a report of a tick not checkable yet from its worker's verified report of
        the tick before (docs/protocol.md §8.1), at once: a real report is then never pushed
        out by junk that comes after it while this replica still fuses that tick."""
        m = self.meas.get(rep.k)
        prev = self.verified.get(rep.k - 1, {}).get(rep.wid)
        if m is None or prev is None or rep.epoch != m.epoch:
            return False
        if not self.chains.follows(rep, m, prev):
            return False
        self.verified.setdefault(rep.k, {}).setdefault(rep.wid, rep)
        return True

    def _promote(self, k: int, wid: str | None = None) -> None:
        """Verify the kept reports of tick k (of ``wid``, or every worker) that follow their
        worker's verified report of k − 1."""
        pending = self.pending.get(k, {})
        for w in [wid] if wid is not None else list(pending):
            for rep in pending.get(w, []):
                if w not in self.verified.get(k, {}) and self._follows_verified(rep):
                    del pending[w]
                    break

    def _admit(self, rep: wire.WorkerReport, offline_checked: bool = False) -> None:
        """The exact check of a report of a checkable tick: kept if it is the worker's
        output, else counted as implausible. The offline rules come first, unless
        ``offline_checked`` says the report passed them with the tick's ψ_cmd already."""
        m = self.meas[rep.k]
        if rep.epoch != m.epoch:  # kept before the clock knew the epoch
            self._reject(f"WorkerReport.epoch: {rep.epoch} is not the epoch {m.epoch} of the "
                         f"measurement of tick {rep.k}", wire.RejectReason.EPOCH)
            return
        why = self.chains.verify(rep, m, None if offline_checked
                                 else self.check.problem(rep, m.psi_cmd))
        if why is None:
            self.verified.setdefault(rep.k, {}).setdefault(rep.wid, rep)
            self._promote(rep.k + 1, rep.wid)
        else:
            self._implausible(rep, why)

    def _verify_pending(self, k: int) -> None:
        """Check the reports of tick k kept before it was checkable, oldest first."""
        if not self.checkable(k):
            return
        for wid, reps in self.pending.pop(k, {}).items():
            for rep in reps:
                if wid not in self.verified.get(k, {}):
                    self._admit(rep)

    def _implausible(self, rep: wire.WorkerReport, why: str) -> None:
        wid, k = rep.wid, rep.k
        self.refused.setdefault(k, set()).add(wid)
        self.stats.implausible[wid] = self.stats.implausible.get(wid, 0) + 1
        self._reject(f"WorkerReport of {wid} for tick {k}: {why}", wire.RejectReason.IMPLAUSIBLE)
        self.ratelog.warning(f"implausible-{wid}", "fusion %s: implausible report of %s for "
                             "tick %d: %s", self.cfg.fid, wid, k, why)

    def on_peer_control(self, key: str, payload: bytes) -> None:
        """A replica's control (this one's too): the evidence of the plant's clock
        (``TickClock.heard_control``: a measurement that applied it is credible); another
        replica's fused x̂(k|k) is also an origin a restarted worker may hand off from
        (``fusion/<fid>/state`` serves the same estimate)."""
        c = wire.try_decode_replica(wire.decode_fusion_control, key, payload, None,
                                    run=self.cfg.loop.run_id, bounds=self.bounds,
                                    replicas=self.cfg.loop.fusion_ids, epoch=self.clock.epoch)
        if c is not None:
            self.clock.heard_control(c.k, self.actuate(c.u))
        if c is not None and c.fid != self.cfg.fid and self.measured_k is not None \
                and self.measured_k - MAX_GAP <= c.k <= self.measured_k:
            for rep in self.chains.add_origin(c.k, c.x, c.fid):  # restarts it proves
                if rep.k > self.last_k:
                    self.verified.setdefault(rep.k, {}).setdefault(rep.wid, rep)
            if c.k >= self.last_k - 1 and not c.fallback:
                self.peer_alive.setdefault(c.k, set()).update(c.alive)

    def _reject(self, what: str, reason: wire.RejectReason = wire.RejectReason.RANGE,
                counter: wire.RejectCounter | None = None) -> None:
        (counter or self.rejects).record(wire.WireError(what, reason=reason))
        log.debug("rejected (%s): %s", reason.value, what)

    # -- ticks -----------------------------------------------------------------------------
    def awaited(self, k: int) -> set[str]:
        """The workers tick k waits for: token up, not quarantined, and a report of one of
        the ``SILENT_AFTER`` + 1 ticks up to k in hand (or their token appeared lately). Only
        those ticks count: a worker whose reports are all of later ticks (it re-opened or
        restarted with a hand-off origin ahead of this replica) never reports tick k."""
        recent = k - 1 - self.SILENT_AFTER
        heard: set[str] = set()
        for t in range(recent + 1, k + 1):
            heard |= self.reported_at.get(t, set())
        return {w for w in (self.alive & self.known) - self.quarantined
                if w in heard or self.token_up_at.get(w, -1) > recent} | self.peer_only(k - 1)

    def peer_only(self, k: int) -> set[str]:
        """The workers of the bank a peer fused in tick k and this replica did not (not
        quarantined): their reports of k + 1 reach the peer, so this replica waits for them
        too, until the peer's control of k + 1 (:meth:`missed`). Those both fused are
        awaited as usual (by token and recent reports), so two replicas never wait on each
        other for a worker that died."""
        return (self.peer_alive.get(k, set()) & self.known) - self.own_alive.get(k, set()) \
            - self.quarantined

    def missed(self, k: int, got: Mapping[str, wire.WorkerReport]) -> set[str]:
        """The workers a peer's control of tick k fused that this replica missed twice in a
        row — no verified report of k here, and not fused by it in k − 1 while the peer
        fused them (:meth:`peer_only`): their reports do not reach it. A report that is only
        slower to come here than to the peer is awaited as usual."""
        return ((self.peer_alive.get(k, set()) & self.known) - set(got)) \
            & self.peer_only(k - 1)

    def first_round(self, k: int) -> bool:
        """Lockstep's tick 0: one full round of reports, every worker of the bank (bar the
        quarantined) awaited for up to ``startup_wait``, so that none is silent at the start."""
        return k == 0 and not self.cfg.realtime

    def deadline(self, k: int) -> float:
        return self.cfg.startup_wait if self.first_round(k) else self.cfg.tick_deadline

    def poll(self, now: float) -> wire.FusionControl | None:
        """Fuse the oldest open tick if every awaited worker has reported, its deadline has
        passed, or (real time) a newer measurement is in. None if no tick was due (or its
        control had to be dropped: see :meth:`fuse`), or while a control is held."""
        if not self.seen_at or self.held is not None or self.readopt_pending:
            return None
        k = min(self.seen_at)
        if self.fell_behind(k):
            return None
        got = self.verified.get(k, {})
        whole = self.first_round(k) or k <= self.full_until
        awaited = self.known - self.quarantined if whole else self.awaited(k)
        complete = bool(got) and awaited <= set(got)
        newer = self.cfg.realtime and self.clock.k is not None and self.clock.k > k
        # still awaited: only workers this replica missed, which the peer fused in tick k
        missed = (not complete and awaited - set(got) <= self.peer_only(k - 1)
                  and bool(self.missed(k, got)))
        if complete or newer or missed or now >= self.seen_at[k] + self.deadline(k):
            if not complete:
                if missed:
                    self.stats.missed += 1
                elif newer:
                    self.stats.closed_early += 1
                else:
                    self.stats.deadline_hits += 1
            return self.fuse(k, early=newer and not complete)
        return None

    def fell_behind(self, k: int) -> bool:
        """Whether fusing tick k next would skip ticks this replica never fused, or lag the
        plant's clock by more than ``BEHIND_TICKS``: then (once per episode, re-armed when it
        has caught up) it asks to re-adopt a peer's state first."""
        lag = 0 if self.clock.k is None else self.clock.k - k
        behind = (bool(self.peers) and self.last_k >= 0
                  and (k > self.last_k + 1 or (self.cfg.realtime and lag > BEHIND_TICKS)))
        if not behind:
            self.behind = False
            return False
        if self.behind:
            return False  # tried already: go on with what it has
        self.behind = True
        self._ask_peers(retry_s=0.0)
        log.warning("fusion %s: behind (tick %d next, last fused %d, plant at %s): re-adopting "
                    "a peer's state", self.cfg.fid, k, self.last_k, self.clock.k)
        return True

    def stalled(self, gap_s: float) -> None:
        """The service's loop did not run for ``gap_s`` beyond its wait: re-adopt first (and
        its clock lapses: it missed the plant's measurements)."""
        self.clock.lapse()
        if self.peers:  # a lone replica's fallback is the only control there is
            self.stalled_until = time.monotonic() + READOPT_FOR_S
        if self.peers and self.last_k >= 0 and not self.readopt_pending:
            self._ask_peers(retry_s=READOPT_FOR_S)
            log.warning("fusion %s: did not run for %.1f s: re-adopting a peer's state",
                        self.cfg.fid, gap_s)

    def _ask_peers(self, retry_s: float) -> None:
        """Re-adopt before fusing again; with no answer at all, ask again for ``retry_s``
        (a stall's or a lag's re-adoption: it takes over a resync's, :meth:`missed`)."""
        self.readopt_pending, self.readopted_now, self.resync = True, False, False
        self.readopt_until = time.monotonic() + retry_s if retry_s > 0 else -math.inf

    def _keep_following(self, now: float) -> bool:
        """After a stall, a replica that re-adopted follows its peer — adopts its newest state
        on every turn, fuses and publishes nothing — while some worker's token is not back in
        its view (its link to that worker is not back: a tick fused now would miss its
        report), until ``readopt_until``."""
        return not self.known - self.quarantined <= self.alive and now < self.readopt_until

    def _plausible(self, k: int) -> dict[str, wire.WorkerReport]:
        """The verified report of each worker for tick k; quarantine kept up to date."""
        self._verify_pending(k)
        out = self.verified.pop(k, {})
        for wid in sorted(set(out) | self.refused.pop(k, set())):
            if wid in out:
                self.streak[wid] = 0
                if wid in self.quarantined:
                    self.quarantined.discard(wid)
                    log.info("fusion %s: %s reports plausibly again, re-enters at the floor",
                             self.cfg.fid, wid)
            else:
                self.streak[wid] = self.streak.get(wid, 0) + 1
                if self.streak[wid] >= self.QUARANTINE_AFTER and wid not in self.quarantined:
                    self.quarantined.add(wid)
                    self.core.leave(wid)
                    log.warning("fusion %s: %s quarantined after %d ticks of implausible "
                                "reports", self.cfg.fid, wid, self.streak[wid])
        return out

    def _drop_ticks(self, upto: int) -> None:
        for d in (self.pending, self.verified, self.refused, self.seen_at):
            for old in [j for j in d if j <= upto]:
                del d[old]
        for a in (self.peer_alive, self.own_alive):  # ticks upto − 1 and upto: what tick
            for old in [j for j in a if j < upto - 1]:  # upto and upto + 1 await (missed)
                del a[old]

    def fuse(self, k: int, early: bool = False) -> wire.FusionControl | None:
        """Fuse tick k and publish its control. A tick closed ``early`` (real time: a newer
        measurement is in) with none of its reports at this replica while workers are up
        (it was catching up: those reports came before it could take them) sends no control,
        nor does a fallback while it is re-adopting after a stall (its links, and with them
        the workers' tokens, may not be back yet): the fallback is for a bank with no live
        worker, and this replica knows nothing of tick k that a peer's control or the plant's
        held one would not say better."""
        reports = self._plausible(k)
        self._drop_ticks(k)
        rejected_now = self.rejects.total
        self.last_k = k
        m = self.meas.get(k)
        if m is not None:
            self.chains.advance(k, m, reports, self.known)
        try:
            fused = self.core.fuse(k, reports, rejected=rejected_now - self._rejected_since,
                                   present=self.alive - self.quarantined,
                                   implausible=self.stats.implausible,
                                   quarantined=sorted(self.quarantined),
                                   readopted=self.stats.readopted)
            wire.check_bounds(fused.control, self.bounds)
        except wire.WireError as exc:  # never publish (or die of) an invalid control
            self._reject(f"control of tick {k}: {exc}", wire.RejectReason.OUTPUT)
            self.ratelog.warning("output", "fusion %s: control of tick %d dropped (%s)",
                                 self.cfg.fid, k, exc)
            return None
        self._rejected_since = rejected_now
        if fused.state is not None:
            self.chains.add_origin(k, fused.state.x, self.cfg.fid)  # tick k is fused: its
            #   proofs restart chains (none: its own state was an origin for k + 1 before any)
        self.chains.fused(k)
        self._verify_pending(k + 1)
        self.own_alive[k] = set(fused.control.alive)
        missed = self.missed(k, reports)
        if missed:
            # a peer fused workers whose reports do not reach this replica: its control
            # stands; this one re-adopts the peer's state (and the workers' chains) first
            self.stats.silent += 1
            self.ratelog.log(logging.INFO, "resync", "fusion %s: a peer fused %s in tick %d "
                             "and %d without this replica; re-adopting its state",
                             self.cfg.fid, sorted(missed), k - 1, k)
            self.resync = self.readopt_pending = True
            self.readopt_until = -math.inf
            return None
        if fused.control.fallback and ((early and self.alive - self.quarantined)
                                       or time.monotonic() < self.stalled_until):
            self.stats.silent += 1
            return None
        self.stats.ticks += 1
        if fused.control.fallback:
            self.stats.fallbacks += 1
        for wid in fused.control.missing:
            self.stats.excluded[wid] = self.stats.excluded.get(wid, 0) + 1
        payload = fused.control.encode()
        if fused.state is not None:
            with self._lock:
                self._state_payload = fused.state.encode()
        if fused.move is None and self.core.bank_moves and k % BANK_REPEAT_TICKS == 0:
            self.publish_bank(*self.bank_from)  # the bank in force, for late observers
        if fused.move is not None:
            self.moved(fused.move)
            if not self.cfg.realtime:  # lockstep: the newcomer hands off from this tick
                self.held = (fused.control, payload, fused.move.added.id,
                             time.monotonic() + wire.NEWCOMER_WAIT_S)
                self.release(time.monotonic())
                return fused.control
        self.control_pub.put(payload)
        self.clock.heard_control(k, self.actuate(fused.control.u))
        return fused.control

    def moved(self, move: moving.Move) -> None:
        """A move decided at tick ``move.k``: admit the newcomer (its offline sequences),
        drop the retired, publish the bank of tick k + 1."""
        added, retired = move.added, move.retired.id
        self.check.admit(added)
        self.check.retire(retired)
        self.chains.join(added.id)
        self.chains.retire(retired)
        self.known = set(self.core.ids)
        self.watch_tokens()
        self._slot_occupants_alive()
        self.retired.add(retired)
        for d in (self.streak, self.stats.implausible):
            d.pop(retired, None)
        for wids in self.reported_at.values():
            wids.discard(retired)
        self.quarantined.discard(retired)
        self.token_up_at[added.id] = max(self.last_k, 0)
        log.info("fusion %s: bank moves at tick %d (%s): %s (J=%g, C=%g) takes slot %d from "
                 "%s", self.cfg.fid, move.k, move.kind, added.id, added.J, added.C,
                 move.index, retired)
        self.publish_bank(move.k + 1, move)

    def publish_bank(self, k: int, move: moving.Move | None = None) -> None:
        """This replica's bank from tick ``k`` (a moving bank only); kept to be repeated every
        :data:`BANK_REPEAT_TICKS`, for an observer that attaches later."""
        if self.core.bank_moves:
            self.bank_from = (k, move)
            self.bus.publish(self.bank_key, self.core.bank_message(k, move).encode())

    def release(self, now: float) -> bool:
        """Publish a held control once its newcomer is up and heard — its token is up and its
        answer to the plant's probe reached this replica, so that z(k+1) reaches it and its
        report reaches fusion (a token alone can come before the routes, and the cold
        newcomer then misses z(k+1)) — or at the bound (logged). True when nothing is held
        any more."""
        if self.held is None:
            return True
        control, payload, wid, until = self.held
        ready = wid in self.alive and wid in self.heard
        if not ready and now < until:
            return False
        if not ready:
            log.warning("fusion %s: newcomer %s not up %.0f s after the move of tick %d; "
                        "going on without it", self.cfg.fid, wid, wire.NEWCOMER_WAIT_S,
                        control.k)
        self.held = None
        self.control_pub.put(payload)
        self.clock.heard_control(control.k, self.actuate(control.u))
        return True

    def adopt_peer_state(self, replies: list[BusSample], now: float | None = None) -> bool:
        """A replica that (re)starts in a running loop, or fell behind (``readopt_pending``),
        takes the newest fused state of one of the run's other replicas, for a tick the
        plant's clock has reached (never ahead) and, when behind, not before its own last
        fused tick, so that hot standbys keep one posterior. Returns True if it adopted one.
        Behind after a stall and without any answer, it asks again on its next turn until
        ``READOPT_FOR_S`` has passed (``now``: time.monotonic()), then goes on with its own;
        behind otherwise, or answered only by peers not ahead of it, it asks once."""
        rejoin, self.readopt_pending = self.readopt_pending, False
        resync, self.resync = self.resync, False
        rejoin = rejoin and not resync  # a resync (:meth:`missed`) is no stall: asked once
        self.adopt_pending = False
        now = time.monotonic() if now is None else now
        following = rejoin and self.readopted_now
        if (self.last_k >= 0 and not (rejoin or resync)) or self.clock.k is None:
            return False
        states = []
        answered = False
        for reply in replies:
            st = wire.try_decode_replica(wire.decode_fusion_state, reply.key, reply.payload,
                                         self.rejects, run=self.cfg.loop.run_id, bounds=self.bounds,
                                         replicas=self.cfg.loop.fusion_ids,
                                         epoch=self.clock.epoch)
            if st is None or st.fid == self.cfg.fid:
                continue
            if not self.clock.k - MAX_GAP <= st.k <= self.clock.k:
                self._reject(f"FusionState.k: {st.k} is not a tick the plant's clock "
                             f"({self.clock.k}) has reached lately", wire.RejectReason.TICK)
            elif st.k > self.last_k or (st.k == self.last_k and not following):
                states.append(st)
            else:
                answered = True  # a peer that is not ahead of this replica
        if not states:
            if following:
                self.readopt_pending = self._keep_following(now)  # nothing newer yet
            elif rejoin and not answered and now < self.readopt_until \
                    and not self.clock.holding:
                # its links may not be back yet: ask again — unless the plant's measurements
                # show it holding its control, i.e. no replica publishes: none is ahead
                self.readopt_pending = True
            elif rejoin:
                log.warning("fusion %s: no peer state at or after tick %d to re-adopt in %.1f "
                            "s; going on with its own", self.cfg.fid, self.last_k,
                            READOPT_FOR_S)
            elif resync:
                self.ratelog.warning("resync", "fusion %s: no peer state at or after tick %d "
                                     "to re-adopt; asking again when it next misses a report",
                                     self.cfg.fid, self.last_k)
            return False
        st = max(states, key=lambda s: s.k)
        ahead = st.k > self.last_k  # a peer that went on while this replica did not
        self.core.adopt(st)
        if self.core.bank_moves:
            gone = self.known - set(self.core.ids)
            for slot in self.core.bank.slots:
                if slot.id not in self.known:
                    self.check.admit(slot)
            self.retired |= gone
            self.known = set(self.core.ids)
            self.watch_tokens()
            self._slot_occupants_alive()
            self.publish_bank(st.k + 1)
        self.last_k = st.k
        # the workers' chains start again here: the peer's verified estimates of tick st.k,
        # but this replica's own where it verified that tick's report itself
        own = self.chains.verified_at(st.k)
        self.chains.forget_all(self.known)
        self.chains.adopt(st.k, {**(st.chains or {}), **own})
        self.chains.add_origin(st.k, st.x, st.fid)  # no claims: nothing was checked yet
        self.chains.fused(st.k)
        self._drop_ticks(st.k)
        self._verify_pending(st.k + 1)  # the next tick's reports, kept until it was checkable
        if rejoin:
            self.full_until = st.k + READOPT_FULL_TICKS
            # follow only a peer that is ahead: one stopped as long (both replicas stopped)
            # has nothing newer to give, and following it would fuse nothing for seconds
            self.readopt_pending = ahead and self._keep_following(now)
            if following:
                log.debug("fusion %s: following replica %s at tick %d", self.cfg.fid, st.fid,
                          st.k)
                return True
            self.stats.readopted += 1
            self.readopted_now = True
        log.info("fusion %s: adopted the posterior of replica %s at tick %d", self.cfg.fid,
                 st.fid, st.k)
        return True

    def state_reply(self, selector: str) -> bytes | None:
        """Queryable handler (a zenoh thread): the latest fused state, or no reply. O(1), and
        at most ``state_queries_per_s`` replies a second (a token bucket; a flood of queries
        gets no reply, counted as ``rate``)."""
        with self._lock:
            now = time.monotonic()
            rate = self.cfg.state_queries_per_s
            self._query_budget = min(rate, self._query_budget + (now - self._query_t) * rate)
            self._query_t = now
            if self._query_budget < 1.0:
                limited = True
            else:
                self._query_budget -= 1.0
                limited = False
            payload = self._state_payload
        if limited:
            self._reject("state query over the rate limit", wire.RejectReason.RATE)
            return None
        return payload

    def timeout(self, now: float) -> float:
        if self.held is not None:
            return 0.02
        if self.readopt_pending:
            return READOPT_PERIOD_S
        if not self.seen_at:
            return 0.1
        k = min(self.seen_at)
        return max(0.0, min(0.1, self.seen_at[k] + self.deadline(k) - now))


Event = tuple[str, str, bytes | bool]


def main(cfg: FusionConfig, stop: threading.Event,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """Run until ``stop`` is set. Returns the exit code."""
    v = cfg.loop.vehicle
    with bus_factory(cfg.session()) as bus:
        fusion = Fusion(cfg, bus)
        events: EventQueue[Event] = EventQueue(maxsize=65536)
        # Callbacks only enqueue (they run on zenoh threads and must not block).
        bus.subscribe(wire.measurement_key(v), lambda k, p: events.put(("m", k, p)))
        bus.subscribe(wire.worker_reports_expr(v), lambda k, p: events.put(("r", k, p)))
        if cfg.loop.secure is None:  # no identity may send a batch there (docs/security.md)
            bus.subscribe(wire.worker_batches_expr(v), lambda k, p: events.put(("b", k, p)))
        bus.subscribe(wire.fusion_controls_expr(v), lambda k, p: events.put(("c", k, p)))
        # after the inputs: answers that reach this replica prove their routes too
        bus.subscribe(wire.ready_expr(v, wire.ROLE_WORKER), lambda k, p: events.put(("w", k, p)))
        bus.subscribe(wire.probe_key(v), lambda k, p: events.put(("p", k, p)))
        fusion.watch_tokens(lambda k, up: events.put(("l", k, up)))
        plant_up = threading.Event()  # the plant's token, for the end of a run

        def on_plant_token(key: str, up: bool) -> None:  # zenoh's thread: flip, wake the loop
            if up:
                plant_up.set()
            else:
                plant_up.clear()
            events.put(("e", key, up))

        bus.watch_liveliness(plant_token_key(v), on_plant_token)
        bus.declare_queryable(wire.fusion_state_key(v, cfg.fid), fusion.state_reply)
        # Announce only once every worker of the bank is seen (or after startup_wait), so that
        # a plant waiting for this token starts on a fusion that knows the whole bank.
        announce_by = time.monotonic() + cfg.startup_wait
        announced = False
        log.info("fusion %s up, run %s, deadline %.3f s", cfg.fid, cfg.loop.run_id,
                 cfg.tick_deadline)
        freeze_heap()  # the start-up heap out of the loop's collections
        while not stop.is_set():
            if run_ended(plant_up.is_set(), fusion.clock.k, cfg.loop.scenario.steps):
                log.info("fusion %s: the plant ended the run", cfg.fid)
                break
            now = time.monotonic()
            if not announced and (fusion.alive >= fusion.known or now >= announce_by):
                bus.declare_token(wire.alive_key(v, wire.ROLE_FUSION, cfg.fid))
                announced = True
            wait = fusion.timeout(now) if announced else 0.05
            ev = events.get(timeout=wait)
            turned, now = now, time.monotonic()
            if now - turned > wait + STALL_S:
                fusion.stalled(now - turned - wait)
            # Everything already queued counts before deciding a tick (after a stall, the
            # reports that did arrive are taken, not dropped for a fallback).
            for kind, key, data in ([ev, *events.drain()] if ev is not None else []):
                if kind == "l":
                    fusion.on_liveliness(key, bool(data))
                elif kind == "m":
                    fusion.on_measurement(data, now)  # type: ignore[arg-type]
                elif kind == "w":
                    fusion.on_worker_ready(key, data)  # type: ignore[arg-type]
                elif kind == "p":
                    fusion.on_probe(data)  # type: ignore[arg-type]
                elif kind == "c":
                    fusion.on_peer_control(key, data)  # type: ignore[arg-type]
                elif kind == "e":
                    pass  # the plant's token: it woke the loop to look at plant_up
                elif kind == "b":
                    fusion.on_batch(key, data, now)  # type: ignore[arg-type]
                else:
                    fusion.on_report(key, data, now)  # type: ignore[arg-type]
            if not fusion.release(now):
                continue  # lockstep: u(k) waits for a newcomer's token
            if fusion.adopt_pending or fusion.readopt_pending:  # joined a running loop, or
                # fell behind: take a peer's posterior before fusing again
                fusion.adopt_peer_state(bus.get(wire.fusion_states_expr(v), timeout=0.25))
            while fusion.seen_at and fusion.poll(now) is not None:  # every tick that is due
                pass
        log.info("fusion %s stopping: %d ticks, %d deadline hits, %d closed early, %d "
                 "fallbacks, %d late, %d re-adoptions, %d unverified reports evicted, %d batches, "
                 "rejected %s, implausible %s", cfg.fid,
                 fusion.stats.ticks, fusion.stats.deadline_hits, fusion.stats.closed_early,
                 fusion.stats.fallbacks, fusion.stats.late, fusion.stats.readopted,
                 fusion.stats.evicted, fusion.stats.batches, fusion.rejects.snapshot(),
                 fusion.stats.implausible)
        if fusion.rejects.last is not None:
            log.info("fusion %s: last rejection: %s", cfg.fid, fusion.rejects.last)
        write_stats(cfg.stats, fusion.rejects, fusion.refused_measurements)
    return 0
