"""The plant service: the vehicle and the clock of the loop.

Each tick it publishes the measurement z(k) with the control it applied over [k−1, k), and
the truth (telemetry), then waits for u(k): with one or two fusion replicas the first valid
control for tick k is applied; with three or more, the first that a majority of the run's
replicas agree on (``pac.core.replicas``), so that one lying replica is outvoted. If none is
decided by its deadline it holds the last control and counts a missed tick. Every control of
every replica is compared with the one applied for its tick, however late it comes, and
disagreements are counted. ``lockstep`` publishes z(k+1) as soon as u(k) is
in (as fast as the loop goes, deterministic); otherwise ticks are paced in real time,
``speed`` times faster than dt. Operator heading commands on ``cmd/heading`` override the
scenario's schedule from the next tick, or from their tick ``k``.

What it admits (docs/protocol.md): a control only if its key's ``<fid>`` equals its ``fid``
and that fid is one of the run's replicas (``fusion_ids``), with every field within the
scenario's ranges (``wire.Bounds``); two different controls for one tick from one replica are
a ``conflict``, counted; controls of different replicas for one tick that do not agree are a
``disagreement``, counted. Heading commands within the scenario's command limit, at most
``commands_per_s`` a second, and scheduled at most ``schedule.HORIZON_TICKS`` ahead
(``pac.plant.schedule``).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Final

import msgpack
import numpy as np

from pac import files, wire
from pac.bus import Bus, BusConfig, BusSample, EventQueue, ZenohBus, security
from pac.core import moving, replicas
from pac.core.scenario import Scenario
from pac.engine.outputs import control_arrays
from pac.plant.schedule import HeadingSchedule
from pac.plant.vehicle import Vehicle
from pac.runtime import (
    DEFAULT_SPEED,
    LoopRef,
    RateLimitedLog,
    freeze_heap,
    option,
    positive_float,
)

log = logging.getLogger("pac.plant")


#: A control is compared with the one applied for its tick if it comes at most this many
#: ticks late (the plant keeps (u, fallback) of each: 10 MB; 3.6 h at 10 Hz, minutes of a
#: lockstep loop).
COMPARED_TICKS: Final = 1 << 17

#: The plant's wait for u(k) when none is given [s]: in lockstep (faults are absorbed by
#: fusion's shorter deadline) ...
LOCKSTEP_CONTROL_DEADLINE: Final = 2.0
#: ... and in real time, as a fraction of the tick period.
REALTIME_DEADLINE_TICKS: Final = 0.9


def default_deadline(period: float | None) -> float:
    """How long the plant waits for u(k) unless told: :data:`LOCKSTEP_CONTROL_DEADLINE` in
    lockstep (``period`` None), :data:`REALTIME_DEADLINE_TICKS` of the tick period in real
    time."""
    return LOCKSTEP_CONTROL_DEADLINE if period is None else REALTIME_DEADLINE_TICKS * period


@dataclass(frozen=True)
class PlantConfig:
    """The plant's config; each field with its ``pac plant`` option (:func:`pac.runtime.option`:
    the flag, its help and default written once, here)."""

    loop: LoopRef
    seed: int = option(0, "noise seed (run 0 of pac simulate)", always=True)
    #: real time, this many times dt; None: lockstep
    speed: float | None = option(
        DEFAULT_SPEED, "real time, X times faster than dt", kind="pace",
        lockstep_help="publish z(k+1) as soon as u(k) is in (deterministic)")
    #: wait for u(k) at most this long [s]; None: :attr:`control_deadline`'s default
    deadline: float | None = option(
        None, f"wait for u(k) at most this long (default: {LOCKSTEP_CONTROL_DEADLINE:g} s "
              f"lockstep, {REALTIME_DEADLINE_TICKS:g} dt / speed real time)",
        metavar="SECONDS", parse=positive_float)
    forever: bool = option(
        False, "after the scenario, keep the vehicle on its last command until stopped")
    record: Path | None = option(
        None, "stream the applied trajectory to FILE, tick by tick (msgpack frames: "
              "docs/outputs.md), and the loop statistics to FILE's .json", metavar="FILE")
    wait_workers: int = option(
        0, "before tick 0 wait until N of the bank's workers answer a readiness probe",
        metavar="N")
    wait_fusion: int = option(
        0, "... and N fusion replicas (of --fusion-ids if given) have heard every one of "
           "them", metavar="N")
    wait_timeout: float = option(
        30.0, "... for at most this long, then start without the missing ones (default "
              "%(default)s)", metavar="SECONDS", parse=positive_float)
    commands_per_s: float = 10.0  # heading commands accepted a second, at most

    @property
    def lockstep(self) -> bool:
        """Publish z(k+1) as soon as u(k) is in, instead of pacing ticks in real time."""
        return self.speed is None

    @property
    def period(self) -> float | None:
        """The tick period dt / speed [s]; None in lockstep."""
        return None if self.speed is None else self.loop.scenario.dt / self.speed

    @property
    def control_deadline(self) -> float:
        """``deadline``, else :func:`default_deadline`."""
        return self.deadline if self.deadline is not None else default_deadline(self.period)

    def session(self) -> BusConfig:
        return self.loop.session(security.PLANT)


#: ``latency_s`` percentiles of the loop summary are over the last this many ticks (a
#: ``--forever`` plant's memory stays bounded); a run of the scenario is shorter.
LATENCY_WINDOW: Final = 65_536
#: The first frame of a plant record (docs/outputs.md, "Files never lie"): its format and
#: version, 3 since the header carries ``n``, ``parameters``, ``paper`` and ``initial`` and
#: a tick's z may be the list of p outputs; :func:`read_record` reads this version alone.
RECORD_FORMAT: Final = "pac.plant-record"
RECORD_VERSION: Final = 3
#: The plant's exit code when its record could not be written (sysexits' EX_IOERR).
EXIT_RECORD_FAILED: Final = 74


class LatencyRing:
    """The control latencies of the last ``size`` ticks, and the largest of all."""

    def __init__(self, size: int = LATENCY_WINDOW) -> None:
        self.values = np.empty(size)
        self.n = 0  # latencies added, all told
        self.max: float | None = None

    def add(self, latency: float) -> None:
        self.values[self.n % self.values.size] = latency
        self.n += 1
        self.max = latency if self.max is None else max(self.max, latency)

    def window(self) -> np.ndarray:
        return self.values[:min(self.n, self.values.size)]


class TrajectoryRecorder:
    """The applied trajectory, streamed tick by tick to ``path`` (msgpack frames, flushed
    every tick) so that the plant's memory does not grow with the ticks and a full disk keeps
    every tick written before it (docs/outputs.md, "Files never lie"). :func:`read_record`
    reads it back as the arrays of ``runs.npz`` (M = 1). Without a path nothing is kept but
    the latencies of the last :data:`LATENCY_WINDOW` ticks (for the summary).

    A write that fails (``ENOSPC``) stops the recording at once: :attr:`error` names the
    path and the cause, the loop goes on, the plant exits :data:`EXIT_RECORD_FAILED`."""

    def __init__(self, sc: Scenario, path: Path | None = None) -> None:
        self.moving = sc.bank.moving
        self.path = path
        self.latencies = LatencyRing()
        self.moves: dict[str, dict[str, Any]] = {}  # newcomer id -> the move, as summarized
        # the verified bank in force, a slot as [id, *θ] in the model's parameter order
        self.slots = [[h.id, *h.theta] for h in sc.hypotheses]
        # a move's entry names θ's parameters but for the paper's (J, C) (Slot.entry)
        self.entry_parameters = None if sc.theta_is_J_C else sc.model.parameters
        self.error: files.OutputError | None = None
        self._file: BinaryIO | None = None
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._file = path.open("wb")
            except OSError as exc:
                raise files.output_error(path, exc) from None
            self._frame({"format": RECORD_FORMAT, "version": RECORD_VERSION,
                         "ids": list(sc.hypothesis_ids), "moving": self.moving,
                         "n": sc.model.n, "parameters": list(sc.model.parameters),
                         "paper": self.entry_parameters is None,
                         "initial": [list(s) for s in self.slots]})

    def _frame(self, obj: Any) -> None:
        f = self._file
        if f is None:
            return
        try:
            f.write(msgpack.packb(obj, use_bin_type=True))
            f.flush()  # every tick reaches the disk's page cache: ENOSPC shows at once
        except OSError as exc:
            self.error = files.output_error(self.path or "", exc, "record stopped")
            log.error("%s", self.error)
            self._file = None
            with contextlib.suppress(OSError):
                f.close()

    def add_move(self, mv: moving.Move, dt: float) -> None:
        """A move the plant verified (:class:`pac.core.moving.MoveVerifier`): its bank from
        tick ``mv.k + 1``, recorded as the one bank history of the record (fid "")."""
        self.slots[mv.index] = [mv.added.id, *mv.added.theta]
        self._frame({"bank": ["", mv.k + 1, [list(s) for s in self.slots]]})
        if mv.added.id not in self.moves:
            self.moves[mv.added.id] = {
                "run": 0, "k": mv.k, "t_s": mv.k * dt, "kind": mv.kind, "index": mv.index,
                "added": mv.added.entry(self.entry_parameters),
                "retired": mv.retired.entry(self.entry_parameters)}

    def add(self, k: int, t: float, z: tuple[float, ...], psi: float, x: np.ndarray, J: float,
            control: wire.FusionControl | None, u: float, latency: float | None,
            published: float) -> None:
        if latency is not None:
            self.latencies.add(latency)
        if self._file is None:
            return
        c = None if control is None else [
            control.fid, list(control.x), [[w, p] for w, p in control.posterior.items()],
            list(control.alive), control.fallback, control.rejected]
        # one output is recorded as a number, p outputs as a list (docs/outputs.md)
        self._frame([k, t, z[0] if len(z) == 1 else list(z), psi, x.tolist(), J, u, latency,
                     published, c])

    def close(self, x_final: np.ndarray | None = None) -> None:
        """End the record (with x(S), for the terminal cost): a record without its end frame
        was cut short."""
        if x_final is not None:
            self._frame({"end": {"x_final": [float(v) for v in x_final]}})
        if self._file is not None:
            try:
                os.fsync(self._file.fileno())
                self._file.close()
            except OSError as exc:
                self.error = files.output_error(self.path or "", exc, "record stopped")
                log.error("%s", self.error)
            self._file = None

    def arrays(self) -> dict[str, np.ndarray]:
        """What :func:`read_record` reads back of the ticks streamed so far."""
        if self.path is None:
            raise ValueError("TrajectoryRecorder.path: None (nothing was recorded)")
        if self._file is not None:
            self._file.flush()
        return read_record(self.path).arrays


@dataclass(frozen=True)
class PlantRecord:
    """A plant record read back: the arrays, and whether it was ended (``complete``)."""

    arrays: dict[str, np.ndarray]
    complete: bool


def read_record(path: Path) -> PlantRecord:
    """The arrays of ``runs.npz`` (M = 1) of a plant record, with ``x_final`` if it was ended.
    A tick without a control (``missed``) holds NaN in ``x_hat`` and ``posterior`` (no
    estimate existed: a gap, not a zero), ``alive`` False and in ``u`` the control the plant
    held. A moving bank's columns are its slots: ``posterior`` and ``alive`` per slot, and
    ``bank_J``, ``bank_C`` (S, N) the θ of slot n at tick k (another model's: ``bank_theta``
    (S, N, P) over its P parameters, as the engine's), from the record's banks: the
    moves the plant verified (:class:`pac.core.moving.MoveVerifier`); a control naming an id
    outside them leaves its tick NaN. A frame cut short by a full disk ends the read; everything
    before it is kept. A record of another version than :data:`RECORD_VERSION` is refused,
    naming its version."""
    header: dict[str, Any] | None = None
    rows: list[list[Any]] = []
    banks: dict[str, list[tuple[int, list[list[Any]]]]] = {}
    x_final: list[float] | None = None
    try:
        with path.open("rb") as f:
            for frame in msgpack.Unpacker(f, raw=False, strict_map_key=False):
                if isinstance(frame, list):
                    rows.append(frame)
                elif "bank" in frame:
                    fid, k, slots = frame["bank"]
                    banks.setdefault(fid, []).append((k, slots))
                elif "end" in frame:
                    x_final = frame["end"]["x_final"]
                elif frame.get("format") == RECORD_FORMAT:
                    header = frame
    except OSError as exc:
        raise files.output_error(path, exc, "cannot read the plant record") from None
    except (ValueError, msgpack.UnpackException) as exc:
        raise ValueError(f"{path}: not a plant record ({exc})") from None
    if header is None:
        raise ValueError(f"{path}: not a plant record (no {RECORD_FORMAT!r} header)")
    if header.get("version") != RECORD_VERSION:
        raise ValueError(f"{path}: plant record 'version' = {header.get('version')!r}: this "
                         f"pac reads version {RECORD_VERSION}")
    arrays = record_arrays(header, rows, banks)
    if x_final is not None:
        arrays["x_final"] = np.array(x_final)
    return PlantRecord(arrays, x_final is not None)


def record_arrays(header: dict[str, Any], rows: list[list[Any]],
                  banks: dict[str, list[tuple[int, list[list[Any]]]]]) -> dict[str, np.ndarray]:
    """The arrays of :func:`read_record` from its frames."""
    S = len(rows)
    controls = [r[9] for r in rows]
    n = header["n"]
    applied = [None if c is None else (dict(c[2]), c[3], c[1]) for c in controls]
    bank: dict[str, np.ndarray] = {}
    if not header["moving"]:
        post, alive, x_hat = control_arrays(header["ids"], applied, n=n)
    else:  # the columns are slots: each tick's from the bank in force
        initial = header["initial"]
        history = {fid: sorted([(0, initial), *[e for e in h if e[0] != 0]],
                               key=lambda e: e[0]) for fid, h in banks.items()}
        N = len(initial)
        post, alive = np.full((S, N), np.nan), np.zeros((S, N), dtype=bool)
        x_hat = np.full((S, n), np.nan)
        theta = np.empty((S, N, len(initial[0]) - 1))
        unplaced = 0  # ticks whose control names ids outside the recorded bank
        for k, c in enumerate(controls):
            fid = "" if c is None else c[0]
            entries = history.get(fid) or next(iter(history.values()), [(0, initial)])
            slots = initial
            for start, s in entries:
                if start <= k:
                    slots = s
            theta[k] = [s[1:] for s in slots]
            try:
                p, a, x = control_arrays([s[0] for s in slots], [applied[k]], first_tick=k,
                                         n=n)
            except ValueError as exc:  # a control over a bank no verified move made
                if not unplaced:
                    log.warning("record: a control outside the verified bank (%s): its "
                                "tick's posterior is left NaN", exc)
                unplaced += 1
                continue
            post[k], alive[k], x_hat[k] = p[0], a[0], x[0]
        bank = ({"bank_J": theta[..., 0], "bank_C": theta[..., 1]}
                if header.get("paper", True) else {"bank_theta": theta})
    col = list(zip(*rows, strict=True)) if rows else [()] * 10
    fid = np.array(["" if c is None else c[0] for c in controls], dtype=object)
    return {
        "t": np.array(col[1], dtype=float),
        "z": np.array(col[2], dtype=float),
        "u": np.array(col[6], dtype=float),
        "x_true": np.array(col[4], dtype=float).reshape(S, n),
        "x_hat": x_hat,
        "posterior": post,
        "alive": alive,
        "psi_cmd": np.array(col[3], dtype=float),
        "J_true": np.array(col[5], dtype=float),
        "missed": np.array([c is None for c in controls], dtype=bool),
        "fallback": np.array([bool(c and c[4]) for c in controls], dtype=bool),
        "latency_s": np.array([np.nan if v is None else v for v in col[7]], dtype=float),
        "applied_fid": fid.astype(str),
        # time.monotonic() when z(k) was published (system-wide clock: comparable with
        # the moment a test or the launcher sent a signal)
        "published_monotonic": np.array(col[8], dtype=float),
        "fusion_rejected": np.array([c[5] if c else 0 for c in controls], dtype=np.int64),
        **bank,
    }


@dataclass
class PlantStats:
    ticks: int = 0
    missed: int = 0
    duplicates: int = 0
    fallbacks: int = 0
    conflicts: int = 0
    no_quorum: int = 0  # ticks missed because no majority of the replicas agreed
    disagreements: int = 0  # ticks whose replicas' controls did not all agree
    commands: int = 0
    waited_s: float = 0.0
    #: fid -> ticks on which its control did not agree with the control applied
    disagreeing: dict[str, int] = field(default_factory=dict)
    readopted: dict[str, int] = field(default_factory=dict)  # fid -> its ``readopted``


class Plant:
    """One tick at a time, on any :class:`Bus`."""

    def __init__(self, cfg: PlantConfig, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        self.vehicle = Vehicle(cfg.loop.scenario, cfg.seed)
        #: this start's epoch: every measurement carries it, and only answers of it count
        #: (docs/protocol.md §4.3), so a previous start's messages are refused as ``epoch``
        self.epoch = secrets.randbelow(wire.MAX_EPOCH) + 1
        self.rejects = wire.RejectCounter()
        self.stats = PlantStats()
        self.recorder = TrajectoryRecorder(cfg.loop.scenario, cfg.record)
        self.bounds = wire.Bounds.for_scenario(cfg.loop.scenario)
        v = cfg.loop.vehicle
        self.keys = (wire.measurement_key(v), wire.truth_key(v), wire.progress_key(v))
        # the keys of every tick, declared once (docs/protocol.md §10)
        self.measurement_pub, self.truth_pub = (bus.declare_publisher(key)
                                                for key in self.keys[:2])
        self.progress_at = -math.inf  # when the progress key was last published [monotonic s]
        self.seen: dict[tuple[int, str], tuple[Any, ...]] = {}  # (k, fid) -> the control
        fids = cfg.loop.fusion_ids
        self.quorum = replicas.quorum(len(fids)) if fids else 1
        self.tick_controls: dict[str, wire.FusionControl] = {}  # fid -> its control of tick k
        #: per tick: (u, fallback, applied) of the control applied, else of the first one
        #: received (applied False), else None — what a late control is compared with
        self.reference: collections.deque[tuple[float, bool, bool] | None] = (
            collections.deque(maxlen=COMPARED_TICKS))
        self.closed = 0  # ticks closed: ``reference`` holds ticks closed - len .. closed - 1
        self.disagreed: set[int] = set()  # ticks whose replicas' controls did not all agree
        self.dissent: set[tuple[int, str]] = set()  # (k, fid) counted in stats.disagreeing
        self.moved_at: set[int] = set()  # ticks at which a replica decided a move
        sc = cfg.loop.scenario
        self.parameters = sc.model.parameters
        self.bank_check = (  # a moving bank's moves, verified (docs/protocol.md §6.9)
            moving.MoveVerifier(sc.hypotheses, sc.bank, sc.dt, cfg.loop.fusion_ids)
            if sc.bank.moving else None)
        self.schedule = HeadingSchedule()  # the operator's heading commands by tick
        self._command_budget, self._command_t = cfg.commands_per_s, time.monotonic()
        self.ratelog = RateLimitedLog(log)

    def publish_tick(self) -> tuple[int, tuple[float, ...], float]:
        sc, veh = self.cfg.loop.scenario, self.vehicle
        k = veh.k
        t = k * sc.dt
        z = veh.measure()
        psi = veh.psi_cmd(k)
        measurement = wire.Measurement(
            run=self.cfg.loop.run_id, epoch=self.epoch, k=k, t=t, z=z[0] if len(z) == 1 else z,
            u_applied=veh.u_prev,
            psi_cmd=psi).encode()
        self.measurement_pub.put(measurement)
        x = veh.x
        self.truth_pub.put(wire.Truth(
            run=self.cfg.loop.run_id, epoch=self.epoch, k=k, t=t,
            x=tuple(x.tolist()), theta=veh.theta(k)).encode())
        now = time.monotonic()
        if now - self.progress_at >= wire.PROGRESS_PERIOD_S:  # `pac run` follows this key
            self.bus.publish(self.keys[2], measurement)
            self.progress_at = now
        return k, z, psi

    def accept(self, sample: BusSample, k: int) -> wire.FusionControl | None:
        """The control of ``sample`` if it is for tick k and admitted, else None."""
        c = wire.try_decode_replica(wire.decode_fusion_control, sample.key, sample.payload,
                                    self.rejects, run=self.cfg.loop.run_id, bounds=self.bounds,
                                    replicas=self.cfg.loop.fusion_ids, epoch=self.epoch)
        if c is None:
            return None
        if c.k > k:
            self.rejects.record(wire.WireError(f"FusionControl.k: {c.k} ahead of tick {k}",
                                               reason=wire.RejectReason.TICK))
            return None
        if self.bank_check is not None and not c.fallback:
            self.bank_check.posterior(c.fid, c.k, c.posterior)
        content = (c.u, c.x, tuple(c.posterior.items()), c.alive, c.fallback)
        first = self.seen.setdefault((c.k, c.fid), content)
        if first != content:
            self.stats.conflicts += 1
            self.ratelog.warning("conflict", "tick %d: two different controls from replica %s "
                                 "(u = %.6g and %.6g)", c.k, c.fid, first[0], c.u)
            return None
        rc = max(self.stats.readopted.get(c.fid, 0), c.readopted)
        if rc:
            self.stats.readopted[c.fid] = rc
        return c

    def take(self, c: wire.FusionControl, k: int) -> wire.FusionControl | None:
        """Note an admitted control ``c`` (of tick k or before) and compare it with the other
        replicas'; return the control to apply for tick k once one is decided: the first
        valid, or with a vote the first that ``quorum`` replicas agree on."""
        if c.k < k:
            self.stats.duplicates += 1  # a standby's (or an outvoted) control of a past tick
            at = c.k - (self.closed - len(self.reference))
            ref = self.reference[at] if 0 <= at < len(self.reference) else None
            if ref is not None and not replicas.agree(c.u, c.fallback, ref[0], ref[1]):
                self._disagreed(c.k)
                if ref[2]:
                    self._dissent(c.k, c.fid, c.u, ref[0])
            return None
        if c.fid in self.tick_controls:
            return None  # the same control again
        if any(not replicas.agree(c.u, c.fallback, o.u, o.fallback)
               for o in self.tick_controls.values()):
            self._disagreed(k)
        self.tick_controls[c.fid] = c
        votes = list(self.tick_controls.values())
        winner = replicas.elected([(v.u, v.fallback) for v in votes], self.quorum)
        return None if winner is None else votes[winner]

    def _disagreed(self, k: int) -> None:
        if k not in self.disagreed:
            self.disagreed.add(k)
            self.stats.disagreements += 1

    def _dissent(self, k: int, fid: str, u: float, applied: float) -> None:
        if (k, fid) not in self.dissent:
            self.dissent.add((k, fid))
            self.stats.disagreeing[fid] = self.stats.disagreeing.get(fid, 0) + 1
            self.ratelog.warning(f"disagree-{fid}", "tick %d: replica %s's control u = %.9g "
                                 "does not agree with the one applied, u = %.9g", k, fid, u,
                                 applied)

    def on_banks(self, samples: list[BusSample]) -> None:
        """The run's replicas' banks (a moving bank): each move verified against the rule
        replayed on the replicas' posteriors (docs/security.md, "Forged bank moves"); a move
        started extends the lockstep hold of its tick, a confirmed one enters the record."""
        if self.bank_check is None:
            return
        for sample in samples:
            b = wire.try_decode_replica(wire.decode_bank, sample.key, sample.payload,
                                        self.rejects, run=self.cfg.loop.run_id,
                                        bounds=self.bounds, replicas=self.cfg.loop.fusion_ids,
                                        epoch=self.epoch)
            if b is not None and b.move is not None:
                reason = self.bank_check.claim(b.fid, wire.core_move(b.move, self.parameters))
                if reason is not None:
                    self.ratelog.warning("bank", "a bank move of tick %d from %s refused "
                                         "(%s)", b.move.k, b.fid, reason)
        for action, move in self.bank_check.step():
            if action == "start":
                self.moved_at.add(move.k)
            elif action == "confirm":
                self.recorder.add_move(move, self.cfg.loop.scenario.dt)

    def wait_control(self, controls: EventQueue[BusSample], banks: EventQueue[BusSample] | None,
                     k: int, published: float) -> wire.FusionControl | None:
        """The first admitted control of tick k by the deadline — in lockstep extended by
        ``wire.NEWCOMER_WAIT_S`` once a replica's Bank says it decided a move at k: it holds
        u(k) until the newcomer is up and has answered this plant's probe (sent every 0.05 s
        meanwhile), which proves the newcomer's routes (docs/protocol.md §6.9)."""
        end = published + self.deadline(k)
        extended = False
        while True:
            step = end if banks is None else min(end, time.monotonic() + 0.05)
            for sample in controls.until(step):
                control = self.accept(sample, k)
                if control is not None:
                    control = self.take(control, k)
                if control is not None:
                    return control
            if banks is not None:
                self.on_banks(banks.drain())
                if not extended and self.cfg.lockstep and k in self.moved_at:
                    end, extended = end + wire.NEWCOMER_WAIT_S, True
                if extended:
                    self.bus.publish(wire.probe_key(self.cfg.loop.vehicle), wire.Probe(
                        run=self.cfg.loop.run_id, epoch=self.epoch, n=k).encode())
            if time.monotonic() >= end:
                return None

    def finish_tick(self, k: int, z: tuple[float, ...], psi: float,
                    control: wire.FusionControl | None,
                    latency: float | None, published: float) -> None:
        veh = self.vehicle
        if control is None:
            self.stats.missed += 1
            u = veh.u_prev  # hold the last control
        else:
            u = veh.actuator(control.u)  # recorded as applied: saturated by u_max
            self.stats.fallbacks += int(control.fallback)
        self.recorder.add(k, k * self.cfg.loop.scenario.dt, z, psi, veh.x, veh.J(k), control, u,
                          latency, published)
        self.close_votes(k, control)
        veh.apply(u)
        self.stats.ticks += 1
        for old in [key for key in self.seen if key[0] < k - 64]:
            del self.seen[old]

    def close_votes(self, k: int, applied: wire.FusionControl | None) -> None:
        """Tick k is done: each replica's control that does not agree with the one applied is
        counted against it; without a control applied, a vote that found no majority is
        counted (``no_quorum``). Later controls of tick k are compared in :meth:`take`."""
        first = next(iter(self.tick_controls.values()), None)
        if applied is not None:
            self.reference.append((applied.u, applied.fallback, True))
            for fid, c in self.tick_controls.items():
                if not replicas.agree(c.u, c.fallback, applied.u, applied.fallback):
                    self._disagreed(k)
                    self._dissent(k, fid, c.u, applied.u)
        elif first is not None:
            self.reference.append((first.u, first.fallback, False))
            self.stats.no_quorum += 1
        else:
            self.reference.append(None)
        self.tick_controls = {}
        self.closed += 1
        if self.closed % COMPARED_TICKS == 0:  # forget what can no longer be compared
            oldest = self.closed - COMPARED_TICKS
            self.disagreed = {j for j in self.disagreed if j >= oldest}
            self.dissent = {(j, f) for j, f in self.dissent if j >= oldest}

    def deadline(self, k: int) -> float:
        """How long to wait for u(k): in lockstep tick 0 is fusion's full first round of
        reports (every worker awaited), so it may take up to ``wait_timeout``."""
        if k == 0 and self.cfg.lockstep:
            return max(self.cfg.control_deadline, self.cfg.wait_timeout)
        return self.cfg.control_deadline

    def apply_heading_commands(self, payloads: list[bytes]) -> None:
        """Take the operator's commands of this run (or of none) into the schedule (each from
        its tick ``k``, or from the current tick if it has none or it is past; none beyond
        the schedule's horizon), then apply what is due."""
        veh = self.vehicle
        for p in payloads:
            cmd = wire.try_decode(wire.decode_heading_command, p, self.rejects,
                                  run=self.cfg.loop.run_id, bounds=self.bounds)
            if cmd is None:
                continue
            if not self._command_allowed():
                self.rejects.record(wire.WireError(
                    f"HeadingCommand: more than {self.cfg.commands_per_s:g} a second",
                    reason=wire.RejectReason.RATE))
                continue
            try:
                self.schedule.add(cmd.psi_cmd, cmd.k, veh.k)
            except wire.WireError as exc:
                self.rejects.record(exc)
                continue
            self.stats.commands += 1
        psi = self.schedule.take_due(veh.k)
        if psi is not None:
            if psi != veh.psi_override:
                self.ratelog.log(logging.INFO, "command", "heading command %.2f deg from tick "
                                 "%d", psi, veh.k)
            veh.psi_override = psi

    def _command_allowed(self) -> bool:
        """A token bucket of ``commands_per_s`` (bursts of as many)."""
        now, rate = time.monotonic(), self.cfg.commands_per_s
        self._command_budget = min(rate, self._command_budget + (now - self._command_t) * rate)
        self._command_t = now
        if self._command_budget < 1.0:
            return False
        self._command_budget -= 1.0
        return True

    def bank_refused(self) -> dict[str, int]:
        """A moving bank's refused moves by the verifier's reason, as ``bank_<reason>``."""
        return {} if self.bank_check is None else {
            f"bank_{r}": n for r, n in self.bank_check.refused.items()}

    def summary(self) -> dict[str, Any]:
        ring = self.recorder.latencies
        lat = ring.window()
        pct = {f"p{q}": float(np.percentile(lat, q)) for q in (50, 90, 99)} if lat.size else {}
        return {
            "ticks": self.stats.ticks, "missed_ticks": self.stats.missed,
            "duplicate_controls": self.stats.duplicates, "fallback_ticks": self.stats.fallbacks,
            "conflicts": self.stats.conflicts, "disagreements": self.stats.disagreements,
            "disagreements_by_replica": dict(sorted(self.stats.disagreeing.items())),
            "no_quorum_ticks": self.stats.no_quorum,
            "readoptions": dict(sorted(self.stats.readopted.items())),
            "heading_commands": self.stats.commands,
            "rejected": {**self.rejects.snapshot(), **self.bank_refused()}, "latency_s": pct,
            "latency_max_s": ring.max,
            "waited_for_peers_s": self.stats.waited_s,
            **({"bank_moves": sorted(self.recorder.moves.values(), key=lambda m: m["k"])}
               if self.recorder.moving else {}),
        }


def wait_for_peers(bus: Bus, cfg: PlantConfig, stop: threading.Event,
                   rejects: wire.RejectCounter | None = None, *, epoch: int) -> bool:
    """Before tick 0, a readiness round trip: probe (``wire.Probe``) every 0.1 s until
    ``wait_workers`` of the bank's workers have answered and ``wait_fusion`` of the run's
    replicas each report having heard every one of them (``wire.Ready``). Each service
    subscribes to its inputs before it listens for the round trip, so then every measurement,
    report and control has its route, and both replicas fuse the whole bank from tick 0.
    Answers count the run's ids, not tokens or messages: ids outside the bank (or outside
    ``fusion_ids``) count for nothing, and so do answers to another ``epoch``'s probes. Each
    probe lists the workers that a replica which answered does not hear yet
    (``Probe.unheard``). False (and a warning) at ``wait_timeout``."""
    if cfg.wait_workers <= 0 and cfg.wait_fusion <= 0:
        return True
    v, bank = cfg.loop.vehicle, set(cfg.loop.worker_key_ids)  # slots, where keys name them
    need = min(cfg.wait_workers, len(bank))
    workers: set[str] = set()
    heard: dict[str, set[str]] = {}
    end = time.monotonic() + cfg.wait_timeout
    n = 0
    with bus.subscribe_queue(wire.ready_expr(v), maxsize=4096) as answers:
        while not stop.is_set() and time.monotonic() < end:
            # the workers a replica that answered does not hear: they re-open their sessions
            # (docs/protocol.md §7, "An unheard worker")
            unheard = sorted(set().union(*(bank - h for h in heard.values())))
            bus.publish(wire.probe_key(v), wire.Probe(run=cfg.loop.run_id, epoch=epoch, n=n,
                                                      unheard=tuple(unheard)).encode())
            n += 1
            for sample in answers.until(min(time.monotonic() + 0.1, end)):
                try:
                    parsed = wire.parse_key(sample.key)
                except wire.WireError as exc:
                    if rejects is not None:
                        rejects.record(exc)
                    continue
                r = wire.try_decode(wire.decode_ready, sample.payload, rejects, run=cfg.loop.run_id,
                                    role=parsed.role, id=parsed.id, epoch=epoch)
                if r is None:
                    continue
                if r.role == wire.ROLE_WORKER and r.id in bank:
                    workers.add(r.id)
                elif r.role == wire.ROLE_FUSION and (cfg.loop.fusion_ids is None
                                                     or r.id in cfg.loop.fusion_ids):
                    heard[r.id] = set(r.heard) & bank
            full = [f for f, h in heard.items() if len(h) >= need and h >= workers]
            if len(workers) >= need and len(full) >= cfg.wait_fusion:
                log.info("ready after %d probes: workers %s, replicas %s", n, sorted(workers),
                         sorted(full))
                return True
    log.warning("starting without every peer: workers answered %s, replicas heard %s",
                sorted(workers), {f: sorted(h) for f, h in heard.items()})
    return False


def main(cfg: PlantConfig, stop: threading.Event,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus) -> int:
    """Run the scenario (and, with ``forever``, keep going) until done or ``stop``."""
    sc = cfg.loop.scenario
    with bus_factory(cfg.session()) as bus:
        plant = Plant(cfg, bus)
        controls = bus.subscribe_queue(wire.fusion_controls_expr(cfg.loop.vehicle), maxsize=4096)
        banks = (bus.subscribe_queue(wire.fusion_banks_expr(cfg.loop.vehicle), maxsize=4096)
                 if sc.bank.moving else None)
        commands = bus.subscribe_queue(wire.heading_cmd_key(cfg.loop.vehicle))
        bus.declare_token(wire.alive_key(cfg.loop.vehicle, wire.ROLE_PLANT, "plant"))
        t_wait = time.monotonic()
        wait_for_peers(bus, cfg, stop, plant.rejects, epoch=plant.epoch)
        plant.stats.waited_s = time.monotonic() - t_wait
        freeze_heap()  # the start-up heap out of the loop's collections
        log.info("plant up: run %s, %s, %d ticks%s", cfg.loop.run_id,
                 "lockstep" if cfg.lockstep else f"real time x{cfg.speed:g}", sc.steps,
                 " then forever" if cfg.forever else "")
        t0, period = time.monotonic(), cfg.period
        while not stop.is_set() and (cfg.forever or plant.vehicle.k < sc.steps):
            k = plant.vehicle.k
            if period is not None and stop.wait(max(0.0, t0 + k * period - time.monotonic())):
                break
            plant.apply_heading_commands([s.payload for s in commands.drain()])
            published = time.monotonic()
            k, z, psi = plant.publish_tick()
            control = plant.wait_control(controls, banks, k, published)
            latency = time.monotonic() - published if control is not None else None
            plant.finish_tick(k, z, psi, control, latency, published)
            if banks is not None:  # a moving bank: verify the moves of the ticks so far
                plant.on_banks(banks.drain())
            if control is None:
                log.warning("tick %d: no control by the deadline, holding u = %.4g", k,
                            plant.vehicle.u_prev)
        if banks is not None:
            plant.on_banks(banks.drain())
        stats = plant.summary()
        log.info("plant done: %s", stats)
        plant.recorder.close(plant.vehicle.x)  # x(S), for the terminal cost
        if cfg.record is not None:
            try:
                files.write_text(stats_path(cfg.record), json.dumps(stats, indent=2) + "\n")
            except files.OutputError as exc:
                log.error("%s", exc)
                return EXIT_RECORD_FAILED
        if plant.recorder.error is not None:
            return EXIT_RECORD_FAILED
    return 0


def stats_path(record: Path) -> Path:
    """Where the plant writes its loop statistics beside its record (``<record>.json``)."""
    return record.with_suffix(".json")
