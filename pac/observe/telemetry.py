"""Telemetry of a running loop: what an outside observer sees (docs/architecture.md §7, ``pac
monitor``).

:class:`LoopView` is the state of the loop as told by the messages on the wire: the latest
tick, time, measurement, true heading and command, the applied control, every fusion
replica's latest control, the posterior per hypothesis, who holds a liveliness token, missed
ticks, rejected payloads and the tick rate. It is pure (no zenoh, no I/O, no threads): feed it
``(key, payload)`` samples with :meth:`LoopView.on_sample` and liveliness events with
:meth:`LoopView.on_liveliness`, from one thread.

:class:`Observer` wires a :class:`LoopView` to a :class:`~pac.bus.Bus`: it subscribes to
``pac/<vehicle>/**`` and watches ``pac/<vehicle>/alive/**``; the bus callbacks only enqueue
(the bus threading contract) and :meth:`Observer.pump`, on the caller's thread, applies the
queued events to the view::

    with ZenohBus(config) as bus, Observer(bus, "auv0") as obs:
        while not stop.is_set():
            obs.pump(timeout=0.25)
            print(obs.view.tick, obs.view.heading)

Missed ticks. The plant applies at most one control per tick and reports it in the next
measurement (``u_applied`` of z(k+1) is u(k)); when no control of tick k reaches it by its
deadline it holds u(k−1). A tick k is counted as missed when no control for k whose ``u``
equals the ``u_applied`` of measurement k+1 was observed by the time measurement k+2 arrives
(one tick of grace for samples of different publishers that arrive out of order; a control
that proves the tick applied — its u is that u_applied — and arrives later still retracts the
verdict: a lockstep tick lasts a few milliseconds, less than one link's delay). Only ticks
whose own measurement was observed are judged, so attaching mid-run counts nothing spurious.
With an actuator limit the plant applies clip(u, −u_max, u_max) (``[plant] u_max``): a control
so clipped was applied, not missed. The view is told ``u_max`` when it knows the scenario;
otherwise it learns the limit from the first clipped tick it sees — a ``u_applied`` that
differs from the one before (so not a held control: a hold repeats it) and is smaller in
magnitude than a control of that tick of the same sign.

States (:meth:`LoopView.state`): ``waiting`` until the first measurement, ``running``, and
``finished`` once, after ticks, the plant's token and every worker's and replica's have gone
(the plant's record ended and the launcher stopped the rest). A loop process whose token
vanished and came back (a restart, or a spare that took a dead worker's id) counts a restart
(:attr:`LoopView.restarts`); :meth:`LoopView.gone_for` says how long a token has been gone.

A moving bank (docs/protocol.md §6.9). The replicas' :class:`~pac.wire.Bank` messages tell the
bank's slots (id, J, C) in slot order from a tick on, and each move: the newcomer (``m1``,
...) is a hypothesis of the bank once a Bank names it, whatever the scenario's ids, and the
worker of the slot it took is *retired* (:meth:`LoopView.is_retired`), not gone, once its
token vanishes. :attr:`LoopView.bank` is the newest bank seen, :attr:`LoopView.moves` the
last moves (one per newcomer: the replicas agree).
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

from pac import wire
from pac.bus import Bus, BusSample, EventQueue, Handle, LivelinessEvent
from pac.core import model, replicas
from pac.core.scenario import ModelFamily
from pac.wire.ticks import TickClock

#: Ticks of history kept for the sparklines.
HISTORY_TICKS: Final = 240
#: Sliding window of the tick-rate estimate [s].
RATE_WINDOW_S: Final = 2.0
#: Key of :attr:`LoopView.rejected` for samples whose key is not a protocol key.
KEY_REJECTS: Final = "key"
_KEEP_TICKS: Final = 64  # per-tick bookkeeping kept behind the newest tick
#: Moves of a moving bank kept (the newest), and banks kept to tell the slots of a tick.
MOVES_KEPT: Final = 32
#: Hypotheses kept at most: a bank's slots and the controls' ids are each bounded by
#: ``wire.MAX_ENTRIES``; the oldest outside the newest bank go first (forged Bank slot ids
#: cost bounded memory).
HYPOTHESES_KEPT: Final = 2 * wire.MAX_ENTRIES
#: The roles of the loop's own processes (observers' tokens say nothing about the loop).
LOOP_ROLES: Final = (wire.ROLE_PLANT, wire.ROLE_WORKER, wire.ROLE_FUSION)
WAITING: Final = "waiting"
RUNNING: Final = "running"
FINISHED: Final = "finished"


@dataclass
class HypothesisView:
    """What is known of one hypothesis (worker) ``wid``.

    Attributes
    ----------
    wid : worker id.
    theta : its θ from its latest report (``{"J": ..., "C": ...}``), empty until one arrives.
    posterior : p_i of the latest control (None until a control names it).
    report_k : tick of its latest report, or None.
    loglik : ℓ_i of its latest report.
    u : its control u_i of its latest report.
    retired_k : (a moving bank) the first tick it is out of the bank, None while it is in.
    """

    wid: str
    theta: dict[str, float] = field(default_factory=dict)
    posterior: float | None = None
    report_k: int | None = None
    loglik: float | None = None
    u: float | None = None
    retired_k: int | None = None

    @property
    def J(self) -> float | None:
        """The hypothesis's moment of inertia, if a report carried it."""
        return self.theta.get("J")


@dataclass
class ReplicaView:
    """The latest control of one fusion replica ``fid``.

    ``rejected_total`` adds up the replicas' own ``rejected`` counts (report payloads it
    rejected); ``controls`` counts the controls seen from it; ``implausible`` (per worker) and
    ``quarantined`` are those of its latest control, ``readopted`` the largest it reported.
    """

    fid: str
    k: int | None = None
    u: float | None = None
    posterior: dict[str, float] = field(default_factory=dict)
    alive: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    fallback: bool = False
    fallbacks: int = 0
    rejected_total: int = 0
    controls: int = 0
    implausible: dict[str, int] = field(default_factory=dict)
    quarantined: tuple[str, ...] = ()
    readopted: int = 0  # times it re-adopted a peer's state after falling behind


@dataclass(frozen=True)
class TickRow:
    """One tick of history: the measurement, the true reference state (the paper's heading),
    its command and the applied control."""

    k: int
    t: float
    z: float  # the measurement's first output (the paper's heading)
    heading: float  # the true reference state; NaN until the truth of tick k arrives
    psi_cmd: float
    u: float  # NaN until known: u(k), applied over [k, k+1)


class LoopView:
    """The loop as seen from the messages (see the module docstring). Not thread-safe: feed
    and read it from one thread.

    Parameters
    ----------
    vehicle
        Only keys of ``pac/<vehicle>`` are taken; others are ignored (not rejected).
    run
        If given, payloads of another run are rejected (reason ``run``). If None, the view
        follows the run of the latest measurement: when it changes, the per-run state resets
        and messages of other runs are ignored (counted in :attr:`ignored`).
    clock
        Monotonic clock for the tick rate and the times tokens have been gone; ``now``
        arguments override it.
    u_max
        The scenario's actuator limit [V], if known (None: learned, see the module docstring).
    model
        The scenario's model (default: the paper's): which state is the reference
        (:attr:`heading`), and the names and units a view of it shows.
    """

    def __init__(self, vehicle: str = wire.DEFAULT_VEHICLE, *, run: str | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 u_max: float | None = None, model: ModelFamily | None = None) -> None:
        self.vehicle = vehicle
        self.u_max = u_max
        self.model = model if model is not None else ModelFamily()
        self._prefix = wire.vehicle_prefix(vehicle) + "/"
        self._fixed_run = run
        self._clock = clock
        self._new_loop()
        self.rejected: dict[str, wire.RejectCounter] = {}
        self.alive: dict[str, set[str]] = {}
        self.samples = 0
        self.ignored = 0
        self.dropped = 0  # events the feeding queue dropped (set by Observer)
        self.run: str | None = run
        self._reset_run()

    # -- state ------------------------------------------------------------------------------
    def _new_loop(self) -> None:
        """Forget the processes of a loop that finished: the next tokens are a new loop's."""
        self.restarts: dict[tuple[str, str], int] = {}  # (role, id) -> times it came back
        self._gone_at: dict[tuple[str, str], float] = {}  # (role, id) -> when it went
        self._seen: set[tuple[str, str]] = set()  # loop tokens seen in this loop
        self.finished_at: float | None = None

    def _reset_run(self) -> None:
        self.tick: int | None = None
        self.t: float | None = None
        self.z: float | None = None
        #: the true reference state (the paper's heading) of the latest truth
        self.heading: float | None = None
        self.heading_tick: int | None = None
        #: the true state and θ of the latest truth, by name (x empty if of another size)
        self.x_true: dict[str, float] = {}
        self.theta_true: dict[str, float] = {}
        self.psi_cmd: float | None = None
        self.operator_psi_cmd: float | None = None
        self.u: float | None = None
        self.u_tick: int | None = None
        self.missed_ticks = 0
        self.judged_ticks = 0
        #: ``(k, missed)`` of each tick as it is judged, for a consumer to take (oldest first)
        self.verdicts: collections.deque[tuple[int, bool]] = collections.deque(
            maxlen=_KEEP_TICKS)
        self.hypotheses: dict[str, HypothesisView] = {}
        self.replicas: dict[str, ReplicaView] = {}
        self.posterior_tick: int | None = None
        self.history: collections.deque[TickRow] = collections.deque(maxlen=HISTORY_TICKS)
        self._times: collections.deque[float] = collections.deque()
        self._u_applied: dict[int, float] = {}  # k -> u_applied of measurement k (= u(k-1))
        self._control_u: dict[int, set[float]] = {}  # k -> the u of every control for k seen
        self._control_of: dict[tuple[int, str], float] = {}  # (k, fid) -> its first u
        self.conflicts = 0
        #: ticks on which two replicas' controls did not agree (``pac.core.replicas``),
        #: among the ticks this observer keeps
        self.disagreements = 0
        self._disagreed: set[int] = set()
        self._controls_of_tick: dict[int, dict[str, tuple[float, bool]]] = {}  # k -> fid -> c
        self._pending: set[int] = set()  # measured ticks not judged yet
        self._missed: set[int] = set()  # ticks judged missed (a late proof retracts them)
        self._clock_ticks = TickClock(trust_first=True)
        #: the newest Bank seen (a moving bank), None for a fixed bank
        self.bank: wire.Bank | None = None
        #: the last moves of a moving bank, oldest first, one per newcomer
        self.moves: collections.deque[wire.BankMove] = collections.deque(maxlen=MOVES_KEPT)
        self.moves_total = 0
        self._banks: dict[int, tuple[wire.BankSlot, ...]] = {}  # first tick -> slots

    # -- input ------------------------------------------------------------------------------
    def on_sample(self, key: str, payload: bytes, now: float | None = None) -> None:
        """One publication as received. Never raises for a bad key or payload: it is counted
        in :attr:`rejected` by kind of key."""
        if not key.startswith(self._prefix):
            self.ignored += 1
            return
        try:
            kind = wire.parse_key(key).kind.value
        except wire.WireError as exc:
            self.samples += 1
            self._reject(KEY_REJECTS, exc)
            return
        if kind == wire.KeyKind.PROGRESS.value:  # copies of measurements, for `pac run`
            self.ignored += 1
            return
        self.samples += 1
        try:
            msg = wire.decode_any(key, payload, run=self._fixed_run)
        except wire.WireError as exc:
            self._reject(kind, exc)
            return
        now = self._clock() if now is None else now
        if isinstance(msg, wire.WorkerReports):  # each entry as if it had come alone
            for rep in msg.reports:
                self._on_message(kind, rep, now)
            return
        self._on_message(kind, msg, now)

    def _on_message(self, kind: str, msg: wire.Message, now: float) -> None:
        epoch = getattr(msg, "epoch", None)
        if (not isinstance(msg, wire.Measurement) and epoch is not None
                and self._clock_ticks.epoch not in (None, epoch)):
            self._reject(kind, wire.WireError(f"{type(msg).__name__}.epoch: {epoch} is not the "
                                              f"plant's epoch {self._clock_ticks.epoch}",
                                              reason=wire.RejectReason.EPOCH))
            return
        if isinstance(msg, wire.Measurement):
            self.on_measurement(msg, now)
        elif isinstance(msg, wire.Truth):
            self.on_truth(msg)
        elif isinstance(msg, wire.WorkerReport):
            self.on_report(msg)
        elif isinstance(msg, wire.FusionControl):
            self.on_control(msg)
        elif isinstance(msg, wire.HeadingCommand):
            self.on_heading_command(msg)
        elif isinstance(msg, wire.Bank):
            self.on_bank(msg)
        # FusionState travels as query replies, not samples: nothing to show

    def on_liveliness(self, key: str, alive: bool, now: float | None = None) -> None:
        """A token ``pac/<vehicle>/alive/<role>/<id>`` appeared or vanished (at ``now``)."""
        try:
            parsed = wire.parse_key(key)
        except wire.WireError:
            return
        if parsed.kind is not wire.KeyKind.ALIVE or parsed.vehicle != self.vehicle:
            return
        assert parsed.role is not None and parsed.id is not None
        role, ident = parsed.role, parsed.id
        ids = self.alive.setdefault(role, set())
        if role in LOOP_ROLES:
            token = (role, ident)
            now = self._clock() if now is None else now
            if alive and ident not in ids:
                if self.finished_at is not None:
                    self._new_loop()
                if token in self._seen:
                    self.restarts[token] = self.restarts.get(token, 0) + 1
                self._seen.add(token)
                self._gone_at.pop(token, None)
            elif not alive and ident in ids:
                self._gone_at[token] = now
                ids.discard(ident)
                if self.tick is not None and not any(self.alive.get(r) for r in LOOP_ROLES):
                    self.finished_at = now  # the last one of a loop that ran
        (ids.add if alive else ids.discard)(ident)
        if role == wire.ROLE_WORKER and alive:
            self._hypothesis(ident)

    def _reject(self, kind: str, exc: wire.WireError) -> None:
        self.rejected.setdefault(kind, wire.RejectCounter()).record(exc)

    def _same_run(self, run: str | None) -> bool:
        if self._fixed_run is not None or run is None or self.run is None or run == self.run:
            return True
        self.ignored += 1
        return False

    def on_measurement(self, m: wire.Measurement, now: float | None = None) -> None:
        """z(k): the newest tick, and the control applied over [k−1, k)."""
        if self._fixed_run is None and m.run != self.run:
            if self.run is not None:
                self._reset_run()
            self.run = m.run
        now = self._clock() if now is None else now
        held = self._clock_ticks.epoch
        if (self._clock_ticks.observe(m.k, m.epoch, now, m.u_applied)
                and held not in (None, m.epoch)):
            self._reset_run()  # the plant started again: a new loop under the same run id
            self.run = m.run
            self._clock_ticks.observe(m.k, m.epoch, now)
        if self._clock_ticks.refusal is not None:  # not (yet) the plant's clock (pac.wire.ticks)
            self._reject("measurement", wire.WireError(
                f"Measurement (epoch {m.epoch}, k {m.k}): does not continue from epoch "
                f"{self._clock_ticks.epoch}, tick {self._clock_ticks.k}",
                reason=self._clock_ticks.refusal))
            return
        if self.finished_at is not None and (self.tick is None or m.k > self.tick):
            self.finished_at = None  # the loop goes on after all
        self._times.append(now)
        while self._times and self._times[0] < now - RATE_WINDOW_S:
            self._times.popleft()
        if self.tick is None or m.k > self.tick:
            self.tick, self.t, self.z, self.psi_cmd = m.k, m.t, m.outputs[0], m.psi_cmd
            self.history.append(TickRow(m.k, m.t, m.outputs[0], math.nan, m.psi_cmd, math.nan))
        if m.k >= 1 and (self.u_tick is None or m.k - 1 >= self.u_tick):
            self.u, self.u_tick = m.u_applied, m.k - 1
            self._set_history_u(m.k - 1, m.u_applied)
        self._u_applied[m.k] = m.u_applied
        self._pending.add(m.k)
        self._judge(m.k)
        self._prune()

    def on_truth(self, x: wire.Truth) -> None:
        """The true state of tick k: the reference state (the paper's heading x1), every
        state by name and θ."""
        if not self._same_run(x.run):
            return
        states = self.model.states
        if len(x.x) != len(states):  # not the model's state: nothing of it to show
            return
        ref = x.x[self.model.reference_index]
        if self.heading_tick is None or x.k >= self.heading_tick:
            self.heading, self.heading_tick = ref, x.k
            self.x_true = dict(zip(states, x.x, strict=True))
            self.theta_true = dict(x.theta)
        if self.history and self.history[-1].k == x.k:
            row = self.history[-1]
            self.history[-1] = TickRow(row.k, row.t, row.z, ref, row.psi_cmd, row.u)

    @property
    def J_true(self) -> float | None:
        """The true moment of inertia, if the truth carries one (the paper's J)."""
        return self.theta_true.get("J")

    def parameter_names(self) -> list[str]:
        """The model's parameters, then any other name the reports' θ carry (in the order
        seen): the columns of θ in a view."""
        names = dict.fromkeys(self.model.parameters)
        for h in self.hypotheses.values():
            names.update(dict.fromkeys(h.theta))
        return list(names)

    def on_report(self, r: wire.WorkerReport) -> None:
        """A worker's report: its θ (J) and latest tick."""
        if not self._same_run(r.run):
            return
        h = self._hypothesis(r.wid)
        if h.report_k is None or r.k >= h.report_k:
            h.theta, h.report_k, h.loglik, h.u = dict(r.theta), r.k, r.loglik, r.u

    def on_control(self, c: wire.FusionControl) -> None:
        """A fusion replica's control for tick k."""
        if not self._same_run(c.run):
            return
        # the clock's evidence (pac.wire.ticks): as published; an observer does not know the
        # scenario's actuator limit, so a saturated control is no evidence here
        self._clock_ticks.heard_control(c.k, c.u)
        rep = self.replicas.setdefault(c.fid, ReplicaView(c.fid))
        rep.controls += 1
        rep.rejected_total += c.rejected
        rep.fallbacks += int(c.fallback)
        if rep.k is None or c.k >= rep.k:
            rep.k, rep.u, rep.posterior = c.k, c.u, dict(c.posterior)
            rep.alive, rep.missing, rep.fallback = c.alive, c.missing, c.fallback
            rep.implausible, rep.quarantined = dict(c.implausible), c.quarantined
        rep.readopted = max(rep.readopted, c.readopted)
        seen = self._control_of.setdefault((c.k, c.fid), c.u)
        if seen != c.u:
            self.conflicts += 1  # two different controls for one tick from one replica
        others = self._controls_of_tick.setdefault(c.k, {})
        if c.k not in self._disagreed and any(
                not replicas.agree(c.u, c.fallback, u, fb)
                for fid, (u, fb) in others.items() if fid != c.fid):
            self._disagreed.add(c.k)
            self.disagreements += 1
        others.setdefault(c.fid, (c.u, c.fallback))
        first = c.k not in self._control_u
        self._control_u.setdefault(c.k, set()).add(c.u)  # judged as clipped by _applied
        if c.k in self._missed and c.k + 1 in self._u_applied and self._applied(c.k):
            # the plant did apply it (u_applied of k+1 is its u): it only reached this
            # observer late, after measurement k+2 — in lockstep a tick is a few ms
            self._missed.discard(c.k)
            self.missed_ticks -= 1
            self.verdicts.append((c.k, False))
        if first and (self.posterior_tick is None or c.k > self.posterior_tick):
            # the first control per tick gives the posterior shown (replicas agree)
            self.posterior_tick = c.k
            for wid in (*c.posterior, *c.alive, *c.missing):
                self._hypothesis(wid)
            for wid, h in self.hypotheses.items():
                h.posterior = c.posterior.get(wid)
        if first and (self.u_tick is None or c.k > self.u_tick):
            self.u, self.u_tick = c.u, c.k  # provisional until measurement k+1 tells
            self._set_history_u(c.k, c.u)
        self._judge(c.k + 1)

    def on_heading_command(self, cmd: wire.HeadingCommand) -> None:
        """An operator's heading command (the plant applies it from the next tick)."""
        if cmd.run is None or self._same_run(cmd.run):
            self.operator_psi_cmd = cmd.psi_cmd

    def on_bank(self, b: wire.Bank) -> None:
        """A replica's moving bank from tick ``b.k`` (docs/protocol.md §6.9): its slots are
        the bank's hypotheses, the retired slot's worker of its move is out from ``b.k``."""
        if not self._same_run(b.run):
            return
        if b.k not in self._banks:
            self._banks[b.k] = b.slots
            while len(self._banks) > MOVES_KEPT:
                del self._banks[min(self._banks)]
        if self.bank is None or b.k > self.bank.k:
            self.bank = b
        mv = b.move
        if mv is not None and all(m.added.id != mv.added.id for m in self.moves):
            self.moves.append(mv)
            self.moves_total += 1
            self._hypothesis(mv.retired.id).retired_k = mv.k + 1
        for s in b.slots:
            h = self._hypothesis(s.id)
            if not h.theta:
                h.theta = dict(s.theta)

    def slots_at(self, k: int) -> tuple[wire.BankSlot, ...] | None:
        """The slots of a moving bank at tick ``k`` (of the banks seen), None if none
        applies."""
        starts = [start for start in self._banks if start <= k]
        return self._banks[max(starts)] if starts else None

    def _hypothesis(self, wid: str) -> HypothesisView:
        h = self.hypotheses.get(wid)
        if h is None:
            if len(self.hypotheses) >= HYPOTHESES_KEPT:
                keep = {s.id for s in self.bank.slots} if self.bank is not None else set()
                old = next((w for w in self.hypotheses if w not in keep), None)
                if old is not None:
                    del self.hypotheses[old]
            h = self.hypotheses[wid] = HypothesisView(wid)
        return h

    def _set_history_u(self, k: int, u: float) -> None:
        for i in range(len(self.history) - 1, -1, -1):
            row = self.history[i]
            if row.k == k:
                self.history[i] = TickRow(row.k, row.t, row.z, row.heading, row.psi_cmd, u)
                return
            if row.k < k:
                return

    # -- missed ticks -----------------------------------------------------------------------
    def _judge(self, k_next: int) -> None:
        """Judge every pending tick j < k_next whose next measurement (j+1) is known: applied
        if a control for j with u = u_applied(j+1) was seen; missed once measurement j+2 (or
        any later one) has arrived without it."""
        newest = self.tick if self.tick is not None else -1
        for j in sorted(self._pending):
            if j >= k_next or j + 1 not in self._u_applied:
                continue
            if self._applied(j):
                self._pending.discard(j)
                self.judged_ticks += 1
                self.verdicts.append((j, False))
            elif newest >= j + 2:
                self._pending.discard(j)
                self.judged_ticks += 1
                self.missed_ticks += 1
                self._missed.add(j)
                self.verdicts.append((j, True))

    def _applied(self, j: int) -> bool:
        """Whether a control seen for tick j is what the plant applied over [j, j+1): the
        ``u_applied`` of measurement j+1, as the actuator clips it."""
        applied = self._u_applied[j + 1]
        controls = self._control_u.get(j, set())
        if applied in controls:
            return True
        limit = self.u_max
        if limit is None:
            before = self._u_applied.get(j)
            if before is not None and applied != before and any(
                    abs(u) > abs(applied) and u * applied > 0 for u in controls):
                self.u_max = limit = abs(applied)  # a clipped control, not a hold: learned
        return limit is not None and any(
            float(model.saturate(u, limit)) == applied for u in controls)

    def _prune(self) -> None:
        if self.tick is None:
            return
        floor, ceiling = self.tick - _KEEP_TICKS, self.tick + _KEEP_TICKS
        for table in (self._u_applied, self._control_u, self._controls_of_tick):
            for k in [k for k in table if not floor <= k <= ceiling]:
                del table[k]
        self._disagreed = {k for k in self._disagreed if k >= floor}
        for key in [key for key in self._control_of if not floor <= key[0] <= ceiling]:
            del self._control_of[key]
        self._pending = {k for k in self._pending if k >= floor}
        self._missed = {k for k in self._missed if k >= floor}

    # -- output -----------------------------------------------------------------------------
    def ticks_per_s(self, now: float | None = None) -> float:
        """Measurements per second over the last :data:`RATE_WINDOW_S` seconds."""
        now = self._clock() if now is None else now
        times = [t for t in self._times if t >= now - RATE_WINDOW_S]
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    @property
    def rejected_total(self) -> int:
        """Every rejected payload so far, all kinds of key."""
        return sum(c.total for c in self.rejected.values())

    def rejected_by_kind(self) -> dict[str, int]:
        """``{kind of key: count}`` of the non-zero rejection counts."""
        return {kind: c.total for kind, c in sorted(self.rejected.items()) if c.total}

    def state(self) -> str:
        """:data:`WAITING` (no measurement yet), :data:`RUNNING` or :data:`FINISHED`."""
        if self.finished_at is not None:
            return FINISHED
        return WAITING if self.tick is None else RUNNING

    def gone_for(self, role: str, ident: str, now: float | None = None) -> float | None:
        """Seconds since the token of a loop process vanished (None: up, or never seen)."""
        at = self._gone_at.get((role, ident))
        if at is None:
            return None
        return max(0.0, (self._clock() if now is None else now) - at)

    def restarts_of(self, role: str, ident: str) -> int:
        """How many times the token of ``(role, ident)`` vanished and came back."""
        return self.restarts.get((role, ident), 0)

    def is_retired(self, wid: str) -> bool:
        """True once a move of a moving bank retired hypothesis ``wid``."""
        h = self.hypotheses.get(wid)
        return h is not None and h.retired_k is not None

    def bank_ids(self) -> list[str]:
        """The hypotheses the loop runs: the newest bank's slots in slot order (a moving
        bank), else every hypothesis seen that is not retired, by J."""
        if self.bank is not None:
            return [s.id for s in self.bank.slots]
        return [h.wid for h in self.hypothesis_order() if h.retired_k is None]

    def is_alive(self, role: str, ident: str) -> bool:
        """True while ``pac/<vehicle>/alive/<role>/<ident>`` is present."""
        return ident in self.alive.get(role, ())

    def alive_ids(self, role: str) -> list[str]:
        """Ids of the role's live tokens, sorted."""
        return sorted(self.alive.get(role, ()))

    def hypothesis_order(self) -> list[HypothesisView]:
        """Hypotheses sorted by J (those without a known J last), then by id; with a moving
        bank its slots first in slot order, then the others (the retired ones) so sorted."""
        by_J = sorted(self.hypotheses.values(),
                      key=lambda h: (h.J is None, h.J if h.J is not None else 0.0, h.wid))
        if self.bank is None:
            return by_J
        ids = [s.id for s in self.bank.slots]
        return [*(self._hypothesis(wid) for wid in ids), *(h for h in by_J if h.wid not in ids)]

    def snapshot(self, now: float | None = None) -> dict[str, Any]:
        """Plain data of the view (JSON-serializable), e.g. for a log line or a test."""
        return {
            "vehicle": self.vehicle, "run": self.run, "tick": self.tick, "t": self.t,
            "z": self.z, "heading": self.heading, "psi_cmd": self.psi_cmd, "u": self.u,
            "u_tick": self.u_tick, "J_true": self.J_true,
            "posterior": {h.wid: h.posterior for h in self.hypothesis_order()},
            "J": {h.wid: h.J for h in self.hypothesis_order()},
            "alive": {role: sorted(ids) for role, ids in sorted(self.alive.items())},
            "fusion": {fid: {"k": r.k, "u": r.u, "fallback": r.fallback,
                             "missing": list(r.missing), "alive": list(r.alive)}
                       for fid, r in sorted(self.replicas.items())},
            "missed_ticks": self.missed_ticks, "judged_ticks": self.judged_ticks,
            "rejected": self.rejected_by_kind(), "samples": self.samples,
            "ticks_per_s": self.ticks_per_s(now), "dropped": self.dropped,
            "state": self.state(),
            "restarts": {f"{role}-{ident}": n
                         for (role, ident), n in sorted(self.restarts.items())},
            "bank": None if self.bank is None else {
                "k": self.bank.k,
                "slots": [{**slot_entry(s), "posterior": self._hypothesis(s.id).posterior}
                          for s in self.bank.slots],
                "retired": sorted(h.wid for h in self.hypotheses.values()
                                  if h.retired_k is not None),
                "moves_total": self.moves_total,
                "moves": [move_entry(m) for m in self.moves]},
        }


def slot_entry(s: wire.BankSlot) -> dict[str, Any]:
    """A slot as the summary's ``bank.moves`` lists it (docs/outputs.md,
    :meth:`pac.core.moving.Slot.entry`): ``{"id", "J", "C"}`` for the paper's θ = (J, C),
    else J and C None and ``theta`` by name."""
    if s.theta.keys() == {"J", "C"}:
        return {"id": s.id, "J": s.theta["J"], "C": s.theta["C"]}
    return {"id": s.id, "J": None, "C": None, "theta": dict(s.theta)}


def theta_text(theta: Mapping[str, float], sep: str = " ") -> str:
    """``J=15360 C=150``: θ by name as text."""
    return sep.join(f"{p}={v:g}" for p, v in theta.items())


def move_entry(m: wire.BankMove) -> dict[str, Any]:
    """A move as plain data: the summary's ``bank.moves`` entry without run and time."""
    return {"k": m.k, "kind": m.kind, "index": m.index, "added": slot_entry(m.added),
            "retired": slot_entry(m.retired)}


def move_text(m: wire.BankMove) -> str:
    """``tick 122: m1 J=15360 C=150 replaces j1 (slot 0, extend)``: a move as a line."""
    return (f"tick {m.k}: {m.added.id} {theta_text(m.added.theta)} replaces "
            f"{m.retired.id} (slot {m.index}, {m.kind})")


Event = tuple[float, BusSample | LivelinessEvent]
"""``(monotonic receive time, sample or liveliness event)``, as queued by :class:`Observer`."""


class Observer:
    """Feeds a :class:`LoopView` from a bus: subscriptions on ``pac/<vehicle>/**`` and
    ``pac/<vehicle>/alive/**`` whose callbacks only enqueue; :meth:`pump` applies the queue
    to :attr:`view` on the caller's thread.

    Parameters
    ----------
    bus
        Any :class:`~pac.bus.Bus`; the observer does not close it.
    vehicle, run, u_max, model
        As in :class:`LoopView`.
    view
        A view to feed (default: a new one).
    maxsize
        Bound of the event queue; when full the oldest event is dropped (counted in
        ``view.dropped``).
    """

    def __init__(self, bus: Bus, vehicle: str = wire.DEFAULT_VEHICLE, *,
                 run: str | None = None, view: LoopView | None = None,
                 maxsize: int = 65536, u_max: float | None = None,
                 model: ModelFamily | None = None) -> None:
        self.bus = bus
        self.vehicle = vehicle
        self.view = view if view is not None else LoopView(vehicle, run=run, u_max=u_max,
                                                           model=model)
        self._queue: EventQueue[Event] = EventQueue(maxsize)
        self._handles: list[Handle] = []

    def start(self) -> Observer:
        """Declare the subscriber and the liveliness watcher (history: tokens present now are
        reported at once). Idempotent."""
        if not self._handles:
            q, clock = self._queue, time.monotonic
            self._handles.append(self.bus.subscribe(
                wire.vehicle_expr(self.vehicle),
                lambda k, p: q.put((clock(), BusSample(k, p)))))
            self._handles.append(self.bus.watch_liveliness(
                wire.alive_expr(self.vehicle),
                lambda k, a: q.put((clock(), LivelinessEvent(k, a))), history=True))
        return self

    def pump(self, timeout: float = 0.0) -> int:
        """Wait at most ``timeout`` seconds for an event, then apply every queued event to
        the view. Returns the number applied."""
        first = self._queue.get(timeout=timeout)
        if first is None:
            self.view.dropped = self._queue.dropped
            return 0
        events = [first, *self._queue.drain()]
        self.apply(events)
        self.view.dropped = self._queue.dropped
        return len(events)

    def apply(self, events: Iterable[Event]) -> None:
        """Apply ``(receive time, event)`` pairs to the view (what :meth:`pump` does)."""
        for received, ev in events:
            if isinstance(ev, LivelinessEvent):
                self.view.on_liveliness(ev.key, ev.alive, received)
            else:
                self.view.on_sample(ev.key, ev.payload, received)

    def close(self) -> None:
        """Undeclare the subscriptions (the bus stays open). Idempotent."""
        handles, self._handles = self._handles, []
        for h in reversed(handles):
            h.close()
        self._queue.close()

    def __enter__(self) -> Observer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
