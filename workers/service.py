"""The worker service: hypothesis filters as OS processes (paper §III, Fig. 1), one
hypothesis per process or several (``WorkerConfig.more``) on the process's one session.

On each measurement each hypothesis filters z(k) with the control the plant applied and
publishes its report (ℓ_i, u_i, x̂_i, P_i) on ``pac/<vehicle>/worker/<wid>/report``; a
liveliness token ``pac/<vehicle>/alive/worker/<wid>`` per hypothesis says it is up (in a moving
bank of the security profile its keys name its slot instead, ``s<index>`` for ``<wid>``:
docs/protocol.md §6.9). After a gap it queries the fusion replicas' fused state
(``fusion/<fid>/state``) and resynchronizes; the fusion then lets it back in at the
probability floor. A process of several hypotheses subscribes to the measurements, the
replicas' controls and the probes once and decodes each once (:class:`WorkerGroup`), and puts
its hypotheses' reports of a tick as one :class:`wire.WorkerReports` on
``pac/<vehicle>/worker/<first wid>/reports`` (docs/protocol.md §6.3.1); each hypothesis keeps
its own token, ready key, report bytes (an entry of the batch), hand-off and hearing
(docs/architecture.md §7).

It follows the plant's clock (``pac.wire.ticks``): a jump ahead counts only once the next
measurement confirms it, and it hands off only from a state of one of the run's fusion
replicas, for the tick before the newest measurement it has seen (or that tick itself), never
ahead. Inputs outside the scenario's ranges (``wire.Bounds``) are rejected; should its own
report ever fall outside them, it is dropped (counted, logged at a bounded rate) and the filter
hands off afresh.

A worker the replicas do not hear — its reports in no replica's controls, its id in the plant's
probes' ``unheard`` (``pac.workers.hearing``) — re-opens its zenoh session and hands off
afresh (docs/protocol.md §7, "An unheard worker"). So does a worker whose link to the plant was
lost and made again (the plant's token went and came back: a cut-off host healed, or the plant
restarted): its links to the replicas, lost with it, would each be redialled on a back-off of
its own, up to ``BusConfig.retry_max_ms`` apart, and the replica it reached first would fuse
it while the other one did not. A re-opened session dials every endpoint at once and declares
the worker's token once every replica's token is in view (at most :data:`REPLICAS_WAIT_S`),
so the replicas let it back in on the same tick (docs/protocol.md §7, "A worker's links after
a cut").
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from pac import wire
from pac.bus import Bus, BusConfig, BusSample, EventQueue, ZenohBus, security
from pac.core import bank, model
from pac.core.scenario import Hypothesis, Scenario
from pac.runtime import (
    LoopRef,
    RateLimitedLog,
    freeze_heap,
    option,
    plant_token_key,
    run_ended,
    run_gone,
    stats_option,
    write_stats,
)
from pac.wire.ticks import TickClock
from pac.workers.hearing import Hearing
from pac.workers.hypothesis import HypothesisFilter

log = logging.getLogger("pac.worker")

#: What :func:`serve` returns when the worker's session must be re-opened (never an exit code).
REOPEN = -1
#: On a re-opened session, how long the worker waits for every replica's token before it
#: declares its own [s]: links to reachable replicas come up in milliseconds; a replica that
#: is down costs this once.
REPLICAS_WAIT_S = 1.0


#: A hypothesis outside the grid as ``--theta J=…,C=…`` names it: θ by parameter name (any
#: model's), in the order given.
NamedTheta = dict[str, float]
_THETA_ITEM_RE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)=([^,\s=]+)")
_THETA_SEP_RE = re.compile(r"\s*[,\s]\s*")


def parse_theta(text: str) -> NamedTheta:
    """``J=7680,C=150`` (or ``J=7680 C=150``; any model's parameters, ``J=0.01,b=0.1``) as
    θ by name; ValueError unless each is ``name=value`` once, the value finite and > 0 (a
    moving bank's θ, docs/protocol.md §6.9)."""
    theta: NamedTheta = {}
    for item in _THETA_SEP_RE.split(text.strip()):
        m = _THETA_ITEM_RE.fullmatch(item)
        try:
            if m is None or m[1] in theta:
                raise ValueError
            theta[m[1]] = float(m[2])
        except ValueError:
            raise ValueError(f"theta {text!r}: expected name=value per parameter, each once, "
                             f"e.g. J=7680,C=150") from None
        if not (math.isfinite(theta[m[1]]) and theta[m[1]] > 0):
            raise ValueError(f"theta {text!r}: {m[1]} must be finite and > 0")
    return theta


def theta_text(theta: NamedTheta, sep: str = ",") -> str:
    """``J=…,C=…`` that :func:`parse_theta` reads back exactly (``repr`` of the floats)."""
    return sep.join(f"{p}={v!r}" for p, v in theta.items())


def spare_line(wid: str, theta: NamedTheta | None = None, join_tick: int | None = None,
               slot: int | None = None, more: tuple[str, ...] = ()) -> str:
    """What a spare is told on stdin: ``j1``; ``j1 j2 j3`` for a process of several
    hypotheses (``WorkerConfig.more``); or ``m1 J=7680.0 C=150.0 k=122`` (any model's θ by
    name) for a hypothesis outside the scenario's grid (a moving bank's newcomer, joining at
    tick 122); ``s=3`` at the end names the slot it holds where keys name slots
    (docs/protocol.md §6.9)."""
    parts = [wid, *more] + ([] if theta is None else [theta_text(theta, " ")])
    parts += [] if join_tick is None else [f"k={join_tick}"]
    return " ".join(parts + ([] if slot is None else [f"s={slot}"]))


def parse_spare_line(
        line: str) -> tuple[str, NamedTheta | None, int | None, int | None, tuple[str, ...]]:
    """The id, θ, join tick, slot (each but the id if given) and further ids of a spare's
    stdin line (:func:`spare_line`); ValueError if malformed."""
    wid, *rest = line.split()
    more: list[str] = []
    while rest and "=" not in rest[0]:
        more.append(rest.pop(0))
    join_tick = slot = None
    if rest and rest[-1].startswith("s="):
        text = rest.pop()[2:]
        if not text.isascii() or not text.isdigit():
            raise ValueError(f"slot {text!r}: expected an integer >= 0")
        slot = int(text)
    if rest and rest[-1].startswith("k="):
        join_tick = parse_join_tick(rest.pop()[2:])
    return wid, (parse_theta(" ".join(rest)) if rest else None), join_tick, slot, tuple(more)


def process_name(wids: Sequence[str]) -> str:
    """The supervised name of the worker process hosting ``wids``: ``worker-<wid>``, or
    ``worker-<first>..<last>`` for several (ids hold no ``.``: ``pac.core.checks``)."""
    return f"worker-{wids[0]}" if len(wids) == 1 else f"worker-{wids[0]}..{wids[-1]}"


def parse_join_tick(text: str) -> int:
    """A join tick: an integer >= 1 (a newcomer joins after the move of tick k >= 0)."""
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise ValueError(f"join tick {text!r}: expected an integer >= 1")
    return k


def own_hypothesis(sc: Scenario, wid: str, theta: NamedTheta | None) -> Hypothesis:
    """The hypothesis a worker runs: ``theta`` under ``wid``, else the scenario's ``wid``;
    ValueError for an id outside the scenario's bank without a θ, or a θ that does not name
    the model's parameters."""
    if theta is not None:
        names = sc.model.parameters
        if sorted(theta) != sorted(names):
            raise ValueError(f"--theta {theta_text(theta)}: expected the model's parameters "
                             f"{', '.join(names)}")
        return sc.hypothesis(wid, [theta[p] for p in names])
    if wid not in sc.hypothesis_ids:
        raise ValueError(f"--id {wid!r}: not a hypothesis of scenario {sc.name!r} (ids: "
                         f"{sc.hypothesis_ids}); give --theta for one outside its grid")
    return sc.hypotheses[sc.hypothesis_ids.index(wid)]


def own_sequences(sc: Scenario, h: Hypothesis) -> bank.HypothesisSequences:
    """A hypothesis's offline sequences from tick 0 (:func:`pac.core.bank.sequences_of`)."""
    return bank.sequences_of(sc, (h,))[0]


@dataclass(frozen=True)
class WorkerConfig:
    """A worker process's config; each field with its ``pac worker`` option
    (:func:`pac.runtime.option`: the flag, its help and default written once, here; ``wid``
    and ``more`` are ``--id`` once each, or ``--spare``: :mod:`pac.workers.command`)."""

    loop: LoopRef
    #: the hypothesis; None: a spare (spare_main), never in the security profile
    wid: str | None = option(
        help="hypothesis id from the scenario (sim1/sim2: j1 j2 j3 j4); repeated, the process "
             "hosts each on its one session (--id j1 --id j2)", kind="command")
    handoff_timeout: float = 0.25  # bound on the fused-state query [s]
    #: θ by name of a hypothesis outside the grid (a newcomer)
    theta: NamedTheta | None = option(
        None, "with --id: run this hypothesis θ = (J, C) under the id, one outside the "
              "scenario's grid (a moving bank's newcomer), e.g. J=7680,C=150",
        metavar="J=…,C=…", read=parse_theta, text=theta_text, first=True)
    #: a newcomer's first tick (the move's k + 1), told by its supervisor: its tick clock
    #: starts there, so z(join_tick) is filtered at once (docs/protocol.md §6.9)
    join_tick: int | None = option(
        None, "with --id: the tick this worker joins at (a moving bank's newcomer: the move's "
              "tick + 1); its tick clock starts there so that z(K) is filtered at once",
        metavar="K", parse=parse_join_tick, first=True)
    #: the slot index this worker holds in a moving bank of the security profile (the
    #: newcomer: the retired worker's), named by its keys and certificate ``worker-s<slot>``
    #: (docs/security.md §12); None elsewhere
    slot: int | None = option(
        None, "a moving bank in the security profile: the slot this worker holds (its keys "
              "and its certificate worker-s<INDEX>; a newcomer: the retired worker's)",
        metavar="INDEX", first=True)
    #: at exit, write its refusals by reason here (``pac.runtime.write_stats``; pac run's
    #: summary, docs/outputs.md "loop"); a spare, beside it as ``worker-<wid>.stats.json``
    #: for the id it takes
    stats: Path | None = stats_option(first=True)
    #: the further hypotheses of the scenario's bank this process hosts after ``wid``, on its
    #: one session (docs/architecture.md §7, "Several hypotheses per worker process"); each
    #: keeps its own keys, token and reports
    more: tuple[str, ...] = option((), help="the further hypotheses: --id repeated",
                                   kind="command")

    def __post_init__(self) -> None:
        if self.loop.slot_keys and self.wid is not None and self.slot is None:
            raise ValueError(f"worker {self.wid!r}: slot = None with a moving bank in the "
                             f"security profile, where a worker's keys and certificate name its "
                             f"slot (give --slot INDEX)")
        if not self.loop.slot_keys and self.slot is not None:
            raise ValueError(f"slot = {self.slot!r}: only a moving bank in the security profile "
                             f"names a worker by its slot")
        if self.slot is not None and not 0 <= self.slot < len(self.loop.scenario.hypotheses):
            raise ValueError(f"slot = {self.slot!r}: the bank has slots 0 to "
                             f"{len(self.loop.scenario.hypotheses) - 1}")
        if self.wid is None and self.loop.secure is not None and not self.loop.slot_keys:
            raise ValueError("a spare worker with --secure: a worker's identity is its "
                             "certificate, which a spare cannot take on later; run one process "
                             "per id (a moving bank's spare opens its session once told its "
                             "slot)")
        if self.wid is None and self.theta is not None:
            raise ValueError("a spare worker with a theta: its θ comes with its id on stdin")
        if self.more:
            self._check_more()

    def _check_more(self) -> None:
        wids = [self.wid, *self.more]
        if self.wid is None:
            raise ValueError(f"more = {list(self.more)!r} for a spare: a spare becomes one "
                             f"hypothesis")
        if len(set(wids)) != len(wids):
            raise ValueError(f"ids {wids!r}: a hypothesis twice in one worker process")
        for name, value in (("theta", self.theta), ("join_tick", self.join_tick),
                            ("slot", self.slot)):
            if value is not None:
                raise ValueError(f"{name} = {value!r} with several ids {wids!r}: only a "
                                 f"process of one hypothesis (a moving bank's newcomer) has one")
        if self.loop.secure is not None:
            raise ValueError(f"ids {wids!r} with --secure: a worker's identity is its "
                             f"certificate, which names one hypothesis; run one process per id")

    @property
    def wids(self) -> tuple[str, ...]:
        """The hypotheses this process hosts, ``wid`` first (none for a spare)."""
        return () if self.wid is None else (self.wid, *self.more)

    def hosted(self) -> tuple[WorkerConfig, ...]:
        """One config per hypothesis this process hosts (each with ``more`` empty)."""
        if not self.more:
            return (self,)
        return tuple(dataclasses.replace(self, wid=w, more=()) for w in self.wids)

    @property
    def key_id(self) -> str | None:
        """The id in this worker's keys and certificate: its slot's ``s<slot>`` when it has a
        slot, else its hypothesis id."""
        return self.wid if self.slot is None else wire.slot_key_id(self.slot)

    def session(self) -> BusConfig:
        if self.key_id is None:
            return self.loop.bus
        return self.loop.session(security.worker_identity(self.key_id))


@dataclass
class WorkerStats:
    reports: int = 0
    handoffs: int = 0
    skipped: int = 0


class Worker:
    """One hypothesis of a worker process: its :class:`HypothesisFilter`, keys, report
    publisher and hearing, on the process's bus, tick clock and refusal counter
    (:class:`WorkerGroup`, which feeds it)."""

    def __init__(self, cfg: WorkerConfig, bus: Bus, clock: TickClock,
                 rejects: wire.RejectCounter, bounds: wire.Bounds,
                 offline: bank.HypothesisSequences | None = None, *,
                 batched: bool = False) -> None:
        sc = cfg.loop.scenario
        if cfg.wid is None:
            raise ValueError("a worker needs an id")
        self.wid = cfg.wid
        h = own_hypothesis(sc, cfg.wid, cfg.theta)
        self.cfg, self.bus, self.clock, self.rejects, self.bounds = (
            cfg, bus, clock, rejects, bounds)
        if offline is None:  # its own only (a 64-bank's every row would cost 64 times more)
            offline = own_sequences(sc, h)
        self.filter = HypothesisFilter(sc, h, offline)
        self.stats = WorkerStats()
        key_id = cfg.key_id
        assert key_id is not None
        self.key_id = key_id
        self.report_key = wire.worker_report_key(cfg.loop.vehicle, key_id)
        #: its reports go in its process's batch (:class:`WorkerGroup`), not on its own key
        self.batched = batched
        self.report_pub = None if batched else bus.declare_publisher(self.report_key)
        self.ready_key = wire.ready_key(cfg.loop.vehicle, wire.ROLE_WORKER, key_id)
        self.ratelog = RateLimitedLog(log)
        self.hearing = Hearing(self.wid)
        self.last_applied: tuple[int, float] | None = None  # (k, u_applied) of the last report

    def attach(self, bus: Bus) -> None:
        """Go on over a re-opened session ``bus``: the filter hands off afresh, since a replica
        that did not hear it has no chain of its reports to check the next one against
        (docs/protocol.md §8.1)."""
        self.bus = bus
        self.report_pub = None if self.batched else bus.declare_publisher(self.report_key)
        self.filter.k = None
        self.hearing.reopened()

    def stale(self, k: int) -> bool:
        """Whether tick ``k`` is one the filter has gone past or filtered (a duplicate)."""
        return self.filter.k is not None and k <= self.filter.k

    def needs_handoff(self, m: wire.Measurement) -> bool:
        """Whether filtering ``m`` takes a hand-off first (not a stale or duplicate tick)."""
        return not self.stale(m.k) and not self.filter.can_step(m.k)

    def on_measurement(self, m: wire.Measurement) -> wire.WorkerReport | None:
        """Filter one measurement, if the filter holds the tick before (after any hand-off),
        and publish the report (a batched one: :meth:`sent` once its batch is out)."""
        if not self.filter.can_step(m.k) or self.stale(m.k):
            self.stats.skipped += 1  # stale, duplicate, or no state to go on from
            return None
        out = self.filter.step(m.k, m.outputs, m.u_applied, m.psi_cmd)
        try:
            report = wire.WorkerReport(
                run=self.cfg.loop.run_id, epoch=m.epoch, k=m.k, wid=self.wid,
                theta=self.filter.theta, loglik=out.loglik, u=out.u, x=out.x, P=out.P,
            )
            wire.check_bounds(report, self.bounds)
        except wire.WireError as exc:  # never publish (or die of) an invalid report
            self.rejects.record(wire.WireError(str(exc), reason=wire.RejectReason.OUTPUT))
            self.ratelog.warning("output", "%s: report of tick %d dropped (%s); the filter "
                                 "hands off afresh", self.wid, m.k, exc)
            self.filter.k = None
            return None
        if self.report_pub is not None:
            self.report_pub.put(report.encode())
            self.sent(m)
        return report

    def sent(self, m: wire.Measurement) -> None:
        """Its report of ``m`` is published: counted, and heard of (``Hearing``)."""
        self.stats.reports += 1
        self.hearing.reported(time.monotonic(), controlled=self.controlled(m))

    def controlled(self, m: wire.Measurement) -> bool:
        """Whether ``m`` applied a new control: its ``u_applied`` is not the previous tick's
        (a plant with no control from any replica holds the last one, docs/protocol.md §3)."""
        last, self.last_applied = self.last_applied, (m.k, m.u_applied)
        return last is not None and last[0] == m.k - 1 and last[1] != m.u_applied

    def answer(self, probe: wire.Probe) -> None:
        """Answer the plant's readiness probe on this hypothesis's ready key."""
        # the probe names workers by key id (a slot, where keys carry slots)
        self.hearing.probed(tuple(self.wid for u in probe.unheard if u == self.key_id),
                            time.monotonic())
        self.bus.publish(self.ready_key, wire.Ready(
            run=self.cfg.loop.run_id, epoch=probe.epoch, n=probe.n, role=wire.ROLE_WORKER,
            id=self.key_id, heard=(), wid=None if self.cfg.slot is None else self.wid).encode())


class WorkerGroup:
    """The service of one worker process: the hypotheses it hosts (one :class:`Worker`
    each; one but where ``cfg.more`` names more, docs/architecture.md §7) on one
    :class:`Bus`, one tick clock and one refusal counter. Each measurement, control and
    probe is decoded once for them all; each hypothesis then filters, answers and is heard
    under its own wid, as a process of its own would, and their reports of a tick go out as
    one batch (:meth:`publish_batches`)."""

    def __init__(self, cfg: WorkerConfig, bus: Bus,
                 sequences: list[bank.HypothesisSequences] | None = None) -> None:
        sc = cfg.loop.scenario
        self.cfg, self.bus = cfg, bus
        self.bounds = wire.Bounds.for_scenario(sc)
        self.clock = TickClock()
        if cfg.join_tick is not None:
            self.clock.start_before(cfg.join_tick)
        self.rejects = wire.RejectCounter()
        #: the plant's measurements refused (also in ``rejects``): the summary's
        #: ``refused_measurements`` (docs/outputs.md)
        self.refused_measurements = wire.RejectCounter(also=self.rejects)
        hosted = cfg.hosted()
        ids = sc.hypothesis_ids
        offline: list[bank.HypothesisSequences | None] = [None] * len(hosted)
        if sequences is not None:  # a spare's: the whole bank's
            offline = [sequences[ids.index(c.wid)] if c.theta is None and c.wid is not None
                       else None for c in hosted]
        elif len(hosted) > 1:  # the hosted hypotheses' rows in one batch
            offline = list(bank.sequences_of(sc, [own_hypothesis(sc, w, None) for w in cfg.wids]))
        #: a process of several hypotheses sends one message a tick with their reports
        #: (docs/protocol.md §6.3.1) on a key of its own, named by its first hypothesis
        self.batched = len(hosted) > 1
        self.workers = [Worker(c, bus, self.clock, self.rejects, self.bounds, seq,
                               batched=self.batched)
                        for c, seq in zip(hosted, offline, strict=True)]
        self.batch_key = wire.worker_batch_key(cfg.loop.vehicle, self.workers[0].key_id)
        self.batch_pub = bus.declare_publisher(self.batch_key) if self.batched else None
        self.capacity = wire.batch_capacity(sc.model.n, len(self.workers[0].filter.theta))
        self.name = "+".join(cfg.wids)  # in the log lines
        self.reopens = 0

    def attach(self, bus: Bus) -> None:
        """Go on over a re-opened session ``bus``: every hypothesis hands off afresh
        (:meth:`Worker.attach`), and the tick clock lapses (``TickClock.lapse``): the loop ran
        on while no session was open, often by more than the ``MAX_GAP`` ticks the clock keeps
        controls for as evidence, so it takes the first two measurements in a row without
        that evidence (docs/protocol.md §7, "An unheard worker")."""
        self.bus = bus
        for w in self.workers:
            w.attach(bus)
        if self.batched:
            self.batch_pub = bus.declare_publisher(self.batch_key)
        self.clock.lapse()
        self.reopens += 1

    def accept(self, payloads: list[bytes]) -> list[wire.Measurement]:
        """The measurements of a batch the plant's clock moves to, in order of arrival. A new
        epoch (the plant started again: a fresh vehicle) drops the filters' states, which
        belong to the previous one."""
        out: list[wire.Measurement] = []
        for payload in payloads:
            m = wire.try_decode(wire.decode_measurement, payload, self.refused_measurements,
                                run=self.cfg.loop.run_id, bounds=self.bounds)
            if m is None:
                continue
            held = self.clock.epoch
            if self.clock.observe(m.k, m.epoch, time.monotonic(), m.u_applied):
                if held is not None and m.epoch != held:
                    for w in self.workers:
                        w.filter.k = None
                    out.clear()
                out.append(m)
            elif self.clock.refusal is not None:
                self.refused_measurements.record(wire.WireError(
                    f"Measurement (epoch {m.epoch}, k {m.k}): does not continue from epoch "
                    f"{self.clock.epoch}, tick {self.clock.k}", reason=self.clock.refusal))
        return out

    def on_measurements(self, valid: list[wire.Measurement]) -> list[wire.WorkerReport]:
        """Each hypothesis filters the newest of ``valid`` it can step to (the newest of all
        when none: it hands off there), hands off first where it must (one query for the
        hypotheses that need the same tick), and reports; the reports published."""
        if not valid:
            return []
        newest = max(valid, key=lambda m: m.k)
        chosen: list[tuple[Worker, wire.Measurement]] = []
        for w in self.workers:
            steppable = [m for m in valid if w.filter.can_step(m.k)]
            chosen.append((w, max(steppable, key=lambda m: m.k) if steppable else newest))
        for k in sorted({m.k for w, m in chosen if w.needs_handoff(m)}):
            self.resync(k, [w for w, m in chosen if m.k == k and w.needs_handoff(m)])
        reports = [(w, m, r) for w, m in chosen if (r := w.on_measurement(m)) is not None]
        if self.batched:
            self.publish_batches(reports)
        return [r for _, _, r in reports]

    def publish_batches(self, reports: list[tuple[Worker, wire.Measurement,
                                                  wire.WorkerReport]]) -> None:
        """One :class:`wire.WorkerReports` per tick reported (more where the hypotheses
        exceed a batch's :attr:`capacity`), then each report counted as sent."""
        assert self.batch_pub is not None
        for k in sorted({m.k for _, m, _ in reports}):
            of_k = [(w, m, r) for w, m, r in reports if m.k == k]
            for i in range(0, len(of_k), self.capacity):
                part = of_k[i:i + self.capacity]
                self.batch_pub.put(wire.WorkerReports(
                    id=self.workers[0].key_id, reports=tuple(r for _, _, r in part)).encode())
                for w, m, _ in part:
                    w.sent(m)

    def on_measurement(self, m: wire.Measurement) -> list[wire.WorkerReport]:
        """:meth:`on_measurements` of one measurement."""
        return self.on_measurements([m])

    def on_controls(self, samples: list[BusSample]) -> None:
        """The replicas' controls: the evidence of the plant's clock
        (``TickClock.heard_control``: a measurement that applied one is credible), and of who
        hears each hypothesis (``Worker.hearing``)."""
        u_max = self.cfg.loop.scenario.u_max
        for sample in samples:
            c = wire.try_decode_replica(wire.decode_fusion_control, sample.key, sample.payload,
                                        None, run=self.cfg.loop.run_id, bounds=self.bounds,
                                        replicas=self.cfg.loop.fusion_ids,
                                        epoch=self.clock.epoch)
            if c is not None:
                self.clock.heard_control(c.k, float(model.saturate(c.u, u_max)))
                now, alive = time.monotonic(), frozenset(c.alive)
                for w in self.workers:
                    w.hearing.control(c.fid, alive, now)

    def on_probe(self, payload: bytes) -> None:
        """Answer the plant's readiness probe on each hypothesis's ready key."""
        probe = wire.try_decode(wire.decode_probe, payload, self.rejects, run=self.cfg.loop.run_id)
        if probe is not None:
            for w in self.workers:
                w.answer(probe)

    def resync(self, k: int, workers: list[Worker]) -> None:
        """Hand-off: ``workers`` adopt the fused estimate x̂(j|j) of one of the run's fusion
        replicas (one query for them all).

        With j = k − 1 a filter can filter tick k at once; with j = k it continues from
        tick k + 1. Anything older is no use and anything newer is ahead of the plant's clock
        (the next tick will ask again). A fresh filter starts from the prior only at tick 0: a
        tick number alone never moves it."""
        # a newcomer at its join tick asks again (a fresh session may not know the
        # replicas' queryables yet): fusion awaits this first report
        fresh = k == self.cfg.join_tick and any(w.filter.k is None for w in workers)
        states: list[wire.FusionState] = []
        for _ in range(3 if fresh else 1):
            replies = self.bus.get(wire.fusion_states_expr(self.cfg.loop.vehicle),
                                   timeout=self.cfg.handoff_timeout)
            states = [s for s in (wire.try_decode_replica(
                wire.decode_fusion_state, r.key, r.payload, self.rejects,
                run=self.cfg.loop.run_id, bounds=self.bounds,
                replicas=self.cfg.loop.fusion_ids, epoch=self.clock.epoch) for r in replies)
                      if s is not None and k - 1 <= s.k <= k]
            if states:
                break
        if not states:
            return
        st = max(states, key=lambda s: s.k)
        for w in workers:
            w.filter.hand_off(st.k, st.x)
            w.stats.handoffs += 1
        log.info("%s: hand-off from fusion %s at tick %d", "+".join(w.wid for w in workers),
                 st.fid, st.k)

    def turn(self, now: float) -> None:
        """A new turn of every hypothesis's hearing (``Worker.hearing``)."""
        for w in self.workers:
            w.hearing.turn(now)

    def unheard(self, now: float) -> str | None:
        """Why a hypothesis of this process is unheard (``Worker.hearing``), or None."""
        for w in self.workers:
            why = w.hearing.unheard(now)
            if why is not None:
                return f"{w.wid}: {why}" if self.cfg.more else why
        return None

    def totals(self) -> WorkerStats:
        """The hypotheses' statistics, summed."""
        return WorkerStats(*(sum(getattr(w.stats, f.name) for w in self.workers)
                             for f in dataclasses.fields(WorkerStats)))


def main(cfg: WorkerConfig, stop: threading.Event,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """Run until ``stop`` is set. Returns the exit code."""
    with bus_factory(cfg.session()) as bus, \
            bus.subscribe_queue(wire.measurement_key(cfg.loop.vehicle)) as measurements:
        group = WorkerGroup(cfg, bus)
        code = serve(group, measurements, stop)
    return reopening(group, stop, bus_factory) if code == REOPEN else code


def reopening(group: WorkerGroup, stop: threading.Event,
              bus_factory: Callable[[BusConfig], Bus]) -> int:
    """Serve on a fresh session each time the replicas do not hear a hypothesis of it."""
    code = REOPEN
    while code == REOPEN and not stop.is_set():
        t0 = time.monotonic()
        with bus_factory(group.cfg.session()) as bus, \
                bus.subscribe_queue(wire.measurement_key(group.cfg.loop.vehicle)) as measurements:
            group.attach(bus)
            missing = wait_for_replicas(bus, group.cfg.loop, stop, REPLICAS_WAIT_S)
            log.info("worker %s: session re-opened in %.3f s (re-open %d)%s", group.name,
                     time.monotonic() - t0, group.reopens,
                     f"; no token of fusion {', '.join(sorted(missing))} yet" if missing else "")
            code = serve(group, measurements, stop)
    return 0 if code == REOPEN else code


def wait_for_replicas(bus: Bus, loop: LoopRef, stop: threading.Event, timeout: float) -> set[str]:
    """Wait until every fusion replica's token is in view on ``bus`` (its link is up), at
    most ``timeout`` [s]; the replicas still not in view. A loop that names no replicas
    (``LoopRef.fusion_ids`` None) has none to wait for."""
    expected = set(loop.fusion_ids or ())
    if not expected:
        return set()
    seen: set[str] = set()
    done = threading.Event()

    def on_token(key: str, up: bool) -> None:  # a zenoh callback: no blocking, no zenoh API
        if up:
            seen.add(key.rsplit("/", 1)[-1])
            if expected <= seen:
                done.set()

    with bus.watch_liveliness(wire.alive_expr(loop.vehicle, wire.ROLE_FUSION), on_token):
        end = time.monotonic() + timeout
        while not done.is_set() and not stop.is_set() and time.monotonic() < end:
            done.wait(min(0.05, max(0.0, end - time.monotonic())))
    return expected - seen


def spare_main(cfg: WorkerConfig, stop: threading.Event, read_wid: Callable[[], str | None],
               on_ready: Callable[[], None] = lambda: None,
               bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """A spare worker: imports done, offline sequences of every hypothesis computed, session
    open on the mesh — then it calls ``on_ready()`` (tells the supervisor), waits for
    ``read_wid()`` (the supervisor's line on stdin, :func:`spare_line`: an id, and a θ for a
    hypothesis outside the grid; None: none will come) and becomes that worker at once
    (``cfg.wid`` is None). It keeps only the
    newest few measurements while it waits (no wake-up per tick), so that its tick clock is
    confirmed by the time it starts (docs/deploy.md, "Spares"). Where a worker's certificate
    names its slot (a moving bank in the security profile) the session is the slot's, so the
    spare opens it only once the line has named the slot."""
    sequences = bank.hypothesis_sequences(cfg.loop.scenario)
    ids = cfg.loop.scenario.hypothesis_ids
    wid: list[str | None] = []
    got = threading.Event()

    def wait_for_wid() -> None:
        wid.append(read_wid())
        got.set()

    def become(line: str) -> WorkerConfig | None:
        try:
            new_id, theta, join_tick, slot, more = parse_spare_line(line)
            for w in (new_id, *more):
                own_hypothesis(cfg.loop.scenario, w, theta if w == new_id else None)
            stats = None if cfg.stats is None else cfg.stats.with_name(
                f"{process_name((new_id, *more))}.stats.json")  # the process it becomes
            return dataclasses.replace(cfg, wid=new_id, theta=theta, join_tick=join_tick,
                                       slot=slot, stats=stats, more=more)
        except ValueError as exc:
            log.error("spare told to become %r: %s (ids: %s)", line, exc, ", ".join(ids))
            return None

    def wait() -> str | None:
        threading.Thread(target=wait_for_wid, name="spare-stdin", daemon=True).start()
        log.info("spare worker up (ids: %s), run %s", ", ".join(ids), cfg.loop.run_id)
        on_ready()
        while not (got.wait(0.1) or stop.is_set()):
            pass
        if stop.is_set() or not wid or wid[0] is None:
            log.info("spare worker stopping unused")
            return None
        return wid[0]

    if cfg.loop.slot_keys:  # its certificate is the slot's: known from the line only
        line = wait()
        own = None if line is None else become(line)
        if own is None:
            return 0 if line is None else 2
        log.info("spare worker takes over as %s", line)
        with bus_factory(own.session()) as bus, \
                bus.subscribe_queue(wire.measurement_key(cfg.loop.vehicle)) as measurements:
            group = WorkerGroup(own, bus, sequences)
            code = serve(group, measurements, stop)
    else:
        with bus_factory(cfg.session()) as bus, \
                bus.subscribe_queue(wire.measurement_key(cfg.loop.vehicle),
                                    maxsize=4) as measurements:
            line = wait()
            own = None if line is None else become(line)
            if own is None:
                return 0 if line is None else 2
            log.info("spare worker takes over as %s", line)
            group = WorkerGroup(own, bus, sequences)
            code = serve(group, measurements, stop)
    return reopening(group, stop, bus_factory) if code == REOPEN else code


#: put in the measurements' queue when the plant's token goes after the last tick, so that the
#: loop ends with the plant at once (before ``pac run`` stops it); a token that goes earlier
#: (a forged one, a plant's restart) wakes nothing and can evict no measurement
PLANT_GONE: Final = BusSample("", b"")


def serve(group: WorkerGroup, measurements: EventQueue[BusSample], stop: threading.Event) -> int:
    """The worker process's loop on its open bus, until ``stop`` is set (declares each
    hypothesis's token first); :data:`REOPEN` when the replicas do not hear one of its
    hypotheses (``Worker.hearing``): the session is the process's, so all re-open."""
    cfg, bus = group.cfg, group.bus
    steps = cfg.loop.scenario.steps
    plant_up = threading.Event()  # the callbacks only flip these (they never block)
    plant_seen = threading.Event()  # the plant's token was up at some time in this session
    plant_back = threading.Event()  # ... and came back after it went (see the module's doc)
    opened_at = time.monotonic()

    def on_plant(_key: str, up: bool) -> None:
        if up:
            if plant_seen.is_set() and not plant_up.is_set():
                plant_back.set()
            plant_seen.set()
            plant_up.set()
        else:
            plant_up.clear()
            if run_ended(False, group.clock.k, steps):  # wake the loop: the run has ended
                measurements.put(PLANT_GONE)

    bus.watch_liveliness(plant_token_key(cfg.loop.vehicle), on_plant)
    # after the measurements: a probe that reaches this worker proves their route
    with bus.subscribe_queue(wire.probe_key(cfg.loop.vehicle), maxsize=64) as probes, \
            bus.subscribe_queue(wire.fusion_controls_expr(cfg.loop.vehicle),
                                maxsize=256) as controls:
        freeze_heap()  # the start-up heap (and a re-opened session) out of the loop's collections
        for w in group.workers:
            bus.declare_token(wire.alive_key(cfg.loop.vehicle, wire.ROLE_WORKER, w.key_id))
            log.info("worker %s (%s) up, run %s", w.wid,
                     ", ".join(f"{p}={v:g}" for p, v in w.filter.theta.items()),
                     cfg.loop.run_id)
        while not stop.is_set():
            if run_ended(plant_up.is_set(), group.clock.k, steps):
                log.info("worker %s: the plant ended the run at tick %d", group.name, steps - 1)
                break
            if run_gone(group.reopens > 0, plant_seen.is_set(), time.monotonic() - opened_at):
                log.info("worker %s: no plant since its session re-opened %.0f s ago: the run "
                         "is over", group.name, time.monotonic() - opened_at)
                break
            if plant_back.is_set():
                log.info("worker %s: its link to the plant is back after it was lost; "
                         "re-opening its zenoh session so that every link is back at once",
                         group.name)
                return REOPEN
            group.turn(time.monotonic())
            group.on_controls(controls.drain())  # every witness in before judging
            why = group.unheard(time.monotonic())
            if why is not None:
                log.warning("worker %s is unheard: %s; re-opening its zenoh session",
                            group.name, why)
                return REOPEN
            for probe in probes.drain():
                group.on_probe(probe.payload)
            first = measurements.get(timeout=0.1)
            group.on_controls(controls.drain())
            if first is None or first is PLANT_GONE:
                continue
            # After a stall only the newest measurement matters; the gap is handed off.
            group.on_measurements(group.accept([s.payload for s in (first, *measurements.drain())
                                                if s is not PLANT_GONE]))
    totals = group.totals()
    log.info("worker %s stopping: %d reports, %d hand-offs, %d session re-opens, %d rejected",
             group.name, totals.reports, totals.handoffs, group.reopens, group.rejects.total)
    write_stats(cfg.stats, group.rejects, group.refused_measurements)
    return 0
