"""Recordings of the loop: every sample on ``pac/<vehicle>/**`` in an MCAP file
(docs/architecture.md §7) that Foxglove opens and plots (docs/foxglove.md).

File layout (MCAP, the robotics ecosystem's recording format; https://mcap.dev/spec): the
channels of :mod:`pac.observe.foxglove`, every one JSON (message encoding ``json``) under a
JSON Schema (schema encoding ``jsonschema``), its kind in the channel metadata ``kind``:

* ``sample``: one channel per protocol key, each message the received message's wire form as
  JSON (schema ``pac.<Message>``);
* ``rejected``: ``/pac/rejected``, each payload or key the protocol refused, with the reason
  and the payload (base64): a recording is evidence;
* ``liveliness``: one channel per token key of ``pac/<vehicle>/alive/**``, ``{"alive": bool}``;
* ``derived``: the quantities to plot (posterior per hypothesis, a moving bank's slots and
  moves, heading truth / estimate / command, u and each u_i, the fused and missing workers,
  missed ticks, latency, who is alive);

``log_time`` and ``publish_time`` are the receive time in ns since the Unix epoch (of the
sample a derived message comes from), ``sequence`` the message's index on its channel; an
optional attachment ``scenario.toml`` (``pac record --scenario``), so that the desired
control can be recomputed from the recording alone; a metadata record ``pac.recording``
(format, vehicle, key expression, start time, counts, the runs seen).

With a run id (``pac record --run``) only that run's messages are written; without one every
run is, and a run after the first is warned of. :func:`read_recording` yields the recorded
entries in the order received; :func:`recording_to_arrays` rebuilds the ``runs.npz`` arrays of
docs/architecture.md §6 (M = 1) of one run from the measurements, the truth and the controls
(and a moving bank's Bank messages), so ``pac figures`` can draw from a recording.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, NamedTuple, Protocol

import msgspec
import numpy as np
import tomllib
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from pac import files, wire
from pac.bus import Bus, BusConfig, EventQueue, Handle, ZenohBus
from pac.core import Array, model
from pac.core import scenario as scenario_mod
from pac.engine import outputs
from pac.observe import foxglove
from pac.observe.foxglove import (
    KIND_REJECTED,
    KIND_SAMPLE,
    LoopChannels,
    Out,
)

log = logging.getLogger("pac.record")

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
METADATA_NAME: Final = "pac.recording"
SCENARIO_ATTACHMENT: Final = "scenario.toml"
FORMAT_VERSION: Final = "2"  # 1: msgpack payloads on schema-less channels
CHUNK_SIZE: Final = 256 * 1024  # bytes; bounds what a SIGKILL can lose
#: ``pac record`` flushes the chunk in progress this often [s]: a full disk is reported within
#: it, and a recording cut short keeps everything before it.
FLUSH_PERIOD_S: Final = 1.0



class RecordingError(ValueError):
    """A recording is unreadable or lacks what was asked of it; names the file."""


def is_recording(path: str | Path) -> bool:
    """True if ``path`` is a file starting with the MCAP magic bytes."""
    p = Path(path)
    if not p.is_file():
        return False
    with p.open("rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


# ---------------------------------------------------------------------------------------------
# writing


class RecordingWriter:
    """An MCAP file of the loop's channels (module docstring), fed ``(receive time, key,
    payload)`` samples and liveliness events.

    Not thread-safe: write from one thread. A path is written as ``<path>.partial``
    (:func:`pac.files.partial_path`) and renamed to ``path`` by :meth:`close` once finished
    (summary, index, footer): a file under its final name is always complete. A write that
    fails (a full disk) raises :class:`pac.files.OutputError` naming the file and closes it;
    the ``.partial`` keeps every chunk written before (:meth:`flush`), readable up to the
    damage.

    Parameters
    ----------
    out
        A path (its directory is created) or a binary stream.
    vehicle, key_expr
        What is recorded (default ``pac/<vehicle>/**``).
    run
        Only this run's messages (:class:`~pac.observe.foxglove.LoopChannels`).
    u_max
        The scenario's actuator limit, for the ``/pac/missed`` verdicts.
    """

    def __init__(self, out: str | Path | IO[bytes], *, vehicle: str = wire.DEFAULT_VEHICLE,
                 key_expr: str | None = None, run: str | None = None,
                 u_max: float | None = None) -> None:
        self._own: IO[bytes] | None = None
        self.path: Path | None = None
        stream: IO[bytes]
        if isinstance(out, (str, Path)):
            self.path = Path(out)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._own = stream = open(files.partial_path(self.path), "wb")  # see close()
            except OSError as exc:
                raise files.output_error(self.path, exc) from None
        else:
            stream = out
        self.name = str(out) if isinstance(out, (str, Path)) else "recording"
        self._writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="pac")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.started_ns = time.time_ns()
        self.vehicle = vehicle
        self.key_expr = key_expr or wire.vehicle_expr(vehicle)
        self.run = run
        self.channels = LoopChannels(vehicle, run=run, u_max=u_max)
        self.counts: dict[str, int] = {}  # key -> samples received
        self.messages = 0  # MCAP messages written, every channel
        self.liveliness_events = 0
        self.flushed_messages = 0  # messages on disk as of the last flush
        self.closed = False

    def _channel(self, spec: foxglove.ChannelSpec) -> int:
        cid = self._channels.get(spec.topic)
        if cid is None:
            sid = self._schemas.get(spec.schema_name)
            if sid is None:
                sid = self._schemas[spec.schema_name] = self._writer.register_schema(
                    name=spec.schema_name, encoding=foxglove.SCHEMA_ENCODING,
                    data=spec.schema_data)
            cid = self._channels[spec.topic] = self._writer.register_channel(
                topic=spec.topic, message_encoding=foxglove.MESSAGE_ENCODING, schema_id=sid,
                metadata=spec.metadata)
        return cid

    def _write(self, outs: list[Out]) -> None:
        try:
            for o in outs:
                cid = self._channel(o.spec)
                seq = self._sequence.get(cid, 0)
                self._sequence[cid] = seq + 1
                self._writer.add_message(channel_id=cid, log_time=o.t_ns, data=o.data,
                                         publish_time=o.t_ns, sequence=seq)
        except OSError as exc:
            raise self._failed(exc) from None
        self.messages += len(outs)

    def flush(self) -> None:
        """Write the chunk in progress and flush the file: what is recorded so far survives a
        full disk or a crash."""
        try:
            self._writer.flush()
        except OSError as exc:
            raise self._failed(exc) from None
        self.flushed_messages = self.messages

    def _failed(self, exc: OSError) -> files.OutputError:
        """Close the file as it is (no footer: nothing more can be written) and name it."""
        self.closed = True
        if self._own is not None:
            with contextlib.suppress(OSError):
                self._own.close()
        where = self.path or self.name
        kept = (f"; the {self.flushed_messages} messages flushed before it are kept in "
                f"{files.partial_path(self.path)}" if self.path is not None else "")
        return files.output_error(where, exc, f"recording stopped{kept}")

    def add_sample(self, t_ns: int, key: str, payload: bytes) -> None:
        """One publication received at ``t_ns`` (ns since the Unix epoch)."""
        self.counts[key] = self.counts.get(key, 0) + 1
        self._write(self.channels.on_sample(t_ns, key, bytes(payload)))
        for run in self.channels.take_new_runs():
            if self.run is not None:
                if run != self.run:
                    log.info("%s: leaving out run %r (recording run %r only)", self.name, run,
                             self.run)
            elif run != self.channels.runs[0]:
                log.warning("%s: another run on the bus: %r after %s; this file now holds "
                            "%d runs (pac record --run RUN_ID records one)", self.name, run,
                            ", ".join(repr(r) for r in self.channels.runs[:-1]),
                            len(self.channels.runs))

    def add_liveliness(self, t_ns: int, key: str, alive: bool) -> None:
        """A liveliness token appeared (``alive``) or vanished at ``t_ns``."""
        self._write(self.channels.on_liveliness(t_ns, key, alive))
        self.liveliness_events += 1

    def add_scenario(self, text: str) -> None:
        """Attach the loop's scenario TOML (``scenario.toml``)."""
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=SCENARIO_ATTACHMENT,
                                    media_type="application/toml", data=text.encode())

    @property
    def samples(self) -> int:
        """Samples received so far."""
        return sum(self.counts.values())

    @property
    def runs(self) -> list[str]:
        """The run ids seen, in order (recorded or, with ``run``, left out)."""
        return list(self.channels.runs)

    def close(self, extra: dict[str, str] | None = None) -> None:
        """Write the metadata record and finish the file. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            ignored = self.channels.ignored
            meta = {"format": FORMAT_VERSION, "vehicle": self.vehicle,
                    "key_expr": self.key_expr, "started_unix_ns": str(self.started_ns),
                    "finished_unix_ns": str(time.time_ns()), "samples": str(self.samples),
                    "keys": str(len(self.counts)), "messages": str(self.messages),
                    "liveliness_events": str(self.liveliness_events),
                    "runs": ",".join(r for r in self.channels.runs if r not in ignored),
                    "left_out_runs": ",".join(ignored), **(extra or {})}
            self._writer.add_metadata(METADATA_NAME, meta)
            self._writer.finish()
            if self._own is not None:
                self._own.flush()
                os.fsync(self._own.fileno())
                self._own.close()
                if self.path is not None:
                    files.partial_path(self.path).replace(self.path)
        except OSError as exc:
            raise self._failed(exc) from None
        finally:
            if self._own is not None:
                self._own.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class SampleSink(Protocol):
    """Where a :class:`Recorder` writes: a :class:`RecordingWriter`, or the live server of
    ``pac foxglove``."""

    vehicle: str
    key_expr: str
    closed: bool

    def add_sample(self, t_ns: int, key: str, payload: bytes) -> None: ...
    def add_liveliness(self, t_ns: int, key: str, alive: bool) -> None: ...
    def close(self, extra: dict[str, str] | None = None) -> None: ...


_Item = tuple[int, str, bytes | bool]  # (receive time ns, key, payload | alive)


class Recorder:
    """Records a bus into a :class:`SampleSink`: the callbacks only enqueue (stamped with the
    receive time); :meth:`pump` writes on the caller's thread.

    Parameters
    ----------
    bus
        Any :class:`~pac.bus.Bus`; not closed by the recorder.
    writer
        Where to write; closed by :meth:`close`.
    liveliness
        Also record the tokens of ``pac/<vehicle>/alive/**``.
    maxsize
        Bound of the queue; when full the oldest sample is dropped (counted in
        :attr:`dropped`), so a stalled disk never blocks a zenoh thread.
    """

    def __init__(self, bus: Bus, writer: SampleSink, *, liveliness: bool = True,
                 maxsize: int = 1 << 20) -> None:
        self.bus, self.writer = bus, writer
        self.liveliness = liveliness
        self._queue: EventQueue[_Item] = EventQueue(maxsize)
        self._handles: list[Handle] = []

    def start(self) -> Recorder:
        """Declare the subscriber (and the liveliness watcher). Idempotent."""
        if not self._handles:
            q, clock = self._queue, time.time_ns
            self._handles.append(self.bus.subscribe(
                self.writer.key_expr, lambda k, p: q.put((clock(), k, p))))
            if self.liveliness:
                self._handles.append(self.bus.watch_liveliness(
                    wire.alive_expr(self.writer.vehicle), lambda k, a: q.put((clock(), k, a)),
                    history=True))
        return self

    @property
    def dropped(self) -> int:
        """Samples lost because the queue was full."""
        return self._queue.dropped

    def pump(self, timeout: float = 0.0) -> int:
        """Wait at most ``timeout`` seconds for a sample, then write every queued one.
        Returns the number written."""
        first = self._queue.get(timeout=timeout)
        if first is None:
            return 0
        items = [first, *self._queue.drain()]
        for t_ns, key, data in items:
            if isinstance(data, bool):
                self.writer.add_liveliness(t_ns, key, data)
            else:
                self.writer.add_sample(t_ns, key, data)
        return len(items)

    def close(self) -> None:
        """Undeclare, write what is still queued, finish the file. Idempotent."""
        handles, self._handles = self._handles, []
        for h in reversed(handles):
            h.close()
        if not self.writer.closed:
            while self.pump(0.0):
                pass
            self.writer.close({"dropped": str(self.dropped)})
        self._queue.close()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@dataclass(frozen=True)
class RecordConfig:
    """``pac record``: where to write, what to record, for how long.

    Attributes
    ----------
    out : the MCAP file (its directory is created).
    vehicle : records ``pac/<vehicle>/**``.
    bus : how to join the mesh.
    token_id : the id of its token ``alive/recorder/<token_id>``
        (:func:`pac.runtime.observer_token_id`).
    duration : stop after this many seconds (None: until stopped).
    liveliness : also record the liveliness tokens.
    scenario : name or TOML path of the loop's scenario, attached to the file (optional); its
        actuator limit judges the ``/pac/missed`` channel.
    run : only this run's messages (None: every run, a run after the first warned of).
    """

    out: Path
    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    token_id: str = field(default_factory=lambda: f"recorder-{os.getpid()}")
    duration: float | None = None
    liveliness: bool = True
    scenario: str | None = None
    run: str | None = None


@dataclass
class RecordStats:
    """What a recording session wrote."""

    samples: int = 0
    keys: int = 0
    liveliness_events: int = 0
    dropped: int = 0
    messages: int = 0
    runs: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)


def scenario_text(spec: str | Path) -> str:
    """The TOML text of a scenario given as for :func:`pac.core.scenario.load` (validated)."""
    scenario_mod.load(spec)  # raises ScenarioError naming the problem
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        return path.read_text()
    return resources.files("pac.core.scenarios").joinpath(f"{spec}.toml").read_text()


def main(cfg: RecordConfig, stop: threading.Event, *,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus,
         ready: threading.Event | None = None) -> RecordStats:
    """Record until ``stop`` is set or ``cfg.duration`` has passed; the file is always
    finished and the session closed. ``ready`` is set once the subscriber is declared."""
    text = scenario_text(cfg.scenario) if cfg.scenario is not None else None
    u_max = scenario_mod.load(cfg.scenario).u_max if cfg.scenario is not None else None
    end = None if cfg.duration is None else time.monotonic() + cfg.duration
    writer = RecordingWriter(cfg.out, vehicle=cfg.vehicle, run=cfg.run, u_max=u_max)
    dropped = 0
    try:
        if text is not None:
            writer.add_scenario(text)
        with bus_factory(cfg.bus) as bus, Recorder(bus, writer,
                                                   liveliness=cfg.liveliness) as rec:
            # announced after the subscriber (declarations travel in order)
            bus.declare_token(wire.alive_key(cfg.vehicle, wire.ROLE_RECORDER, cfg.token_id))
            log.info("recording %s%s to %s", writer.key_expr,
                     "" if cfg.run is None else f" (run {cfg.run})", cfg.out)
            if ready is not None:
                ready.set()
            flush_at = time.monotonic() + FLUSH_PERIOD_S
            while not stop.is_set() and (end is None or time.monotonic() < end):
                left = 0.1 if end is None else max(0.0, min(0.1, end - time.monotonic()))
                rec.pump(left)
                if time.monotonic() >= flush_at:
                    writer.flush()
                    flush_at = time.monotonic() + FLUSH_PERIOD_S
            dropped = rec.dropped
    finally:
        writer.close()  # no-op when the recorder closed it
    kept = [r for r in writer.runs if r not in writer.channels.ignored]
    stats = RecordStats(samples=writer.samples, keys=len(writer.counts),
                        liveliness_events=writer.liveliness_events, dropped=dropped,
                        messages=writer.messages, runs=kept, counts=dict(writer.counts))
    log.info("recorded %d samples on %d keys as %d messages (%d liveliness events, %d dropped; "
             "runs %s) to %s", stats.samples, stats.keys, stats.messages,
             stats.liveliness_events, stats.dropped, ", ".join(kept) or "none", cfg.out)
    return stats


# ---------------------------------------------------------------------------------------------
# reading


_READ_ERRORS: Final = (McapError, ValueError, EOFError, KeyError, OSError)


def _open_reader(path: str | Path) -> tuple[IO[bytes], Any]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such recording")
    if not is_recording(p):
        raise RecordingError(f"{p}: not an MCAP file (bad magic)")
    f = p.open("rb")
    return f, make_reader(f)


class Entry(NamedTuple):
    """One recorded message: receive time [s since the Unix epoch], topic, kind of channel
    and the decoded JSON."""

    t: float
    topic: str
    kind: str
    data: dict[str, Any]


_decode_json: Final = msgspec.json.Decoder(dict[str, Any]).decode


def read_recording(path: str | Path, *, kinds: Collection[str] = (KIND_SAMPLE,)
                   ) -> Iterator[Entry]:
    """Every recorded message on a channel of one of ``kinds`` (default: the protocol
    messages; :data:`~pac.observe.foxglove.KIND_REJECTED`, ``KIND_LIVELINESS`` and
    ``KIND_DERIVED`` for the others), in the order received.

    An unfinished recording (``<file>.partial``: ``pac record`` stopped by a full disk or a
    crash) has no footer; it is read record by record, up to the first damaged one.

    Raises
    ------
    RecordingError
        If the file is not MCAP, is corrupt (a truncated file is read up to the damage) or is
        not of this format (a format-1 recording's channels are msgpack without a schema).
    """
    f, reader = _open_reader(path)
    partial = Path(path).name.endswith(files.PARTIAL_SUFFIX)
    with f:
        try:
            messages = (_unfinished_messages(f) if partial else
                        ((c, m) for _s, c, m in reader.iter_messages(log_time_order=False)))
            for channel, message in messages:
                if channel.message_encoding != foxglove.MESSAGE_ENCODING:
                    raise RecordingError(
                        f"{path}: channel {channel.topic!r} is {channel.message_encoding}, not "
                        f"json: a recording of format 1, which this pac does not read (record "
                        f"the loop again)")
                kind = channel.metadata.get("kind", KIND_SAMPLE)
                if kind in kinds:
                    yield Entry(message.log_time / 1e9, channel.topic, kind,
                                _decode_json(message.data))
        except (*_READ_ERRORS, msgspec.DecodeError) as exc:
            if isinstance(exc, RecordingError):
                raise
            raise RecordingError(f"{path}: unreadable recording ({exc})") from exc


def _unfinished_messages(f: IO[bytes]) -> Iterator[tuple[Channel, Message]]:
    """The messages of a recording without a footer, in the order written, up to the first
    record that cannot be read (where the writing stopped)."""
    channels: dict[int, Channel] = {}
    f.seek(0)  # make_reader may have looked for the footer
    with contextlib.suppress(*_READ_ERRORS):
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                yield channels[record.channel_id], record


def recording_metadata(path: str | Path) -> dict[str, str]:
    """The ``pac.recording`` metadata record (empty for a file without one)."""
    f, reader = _open_reader(path)
    with f:
        try:
            for m in reader.iter_metadata():
                if m.name == METADATA_NAME:
                    return dict(m.metadata)
        except _READ_ERRORS:
            pass
    return {}


def recording_scenario(path: str | Path) -> scenario_mod.Scenario | None:
    """The scenario attached by ``pac record --scenario``, or None."""
    f, reader = _open_reader(path)
    with f:
        try:
            attachments = list(reader.iter_attachments())
        except _READ_ERRORS:
            return None
    for a in attachments:
        if a.name == SCENARIO_ATTACHMENT:
            source = f"{path}:{SCENARIO_ATTACHMENT}"
            try:
                return scenario_mod.from_dict(tomllib.loads(bytes(a.data).decode()), source)
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
                raise RecordingError(f"{source}: not valid TOML ({exc})") from None
    return None


@dataclass
class _Run:
    """The messages of one run, by tick."""

    measurements: dict[int, wire.Measurement] = field(default_factory=dict)
    truth: dict[int, wire.Truth] = field(default_factory=dict)
    controls: dict[int, list[wire.FusionControl]] = field(default_factory=dict)
    theta: dict[str, dict[str, float]] = field(default_factory=dict)
    duplicates: int = 0
    #: a moving bank: fid -> {first tick: slots} of its Bank messages
    banks: dict[str, dict[int, tuple[wire.BankSlot, ...]]] = field(default_factory=dict)
    moves: dict[str, wire.BankMove] = field(default_factory=dict)  # newcomer id -> its move

    def slots_at(self, k: int, fid: str | None, initial: tuple[wire.BankSlot, ...]
                 ) -> tuple[wire.BankSlot, ...]:
        """The slots of tick k in the bank of replica ``fid`` (else of any replica), from
        ``initial`` at tick 0 on; as the plant's record takes them (plant/service.py)."""
        history = self.banks.get(fid or "") or next(iter(self.banks.values()), {})
        starts = [start for start in history if start <= k]
        return history[max(starts)] if starts else initial


def _collect(path: str | Path) -> tuple[dict[str, _Run], list[str], dict[str, dict[str, int]],
                                         int, tuple[float, float]]:
    runs: dict[str, _Run] = {}
    order: list[str] = []  # runs by their first measurement
    rejected: dict[str, dict[str, int]] = {}  # kind of key -> reason -> count

    def reject(kind: str, reason: str) -> None:
        by_reason = rejected.setdefault(kind, {})
        by_reason[reason] = by_reason.get(reason, 0) + 1

    n, t_first, t_last = 0, math.inf, -math.inf
    for entry in read_recording(path, kinds=(KIND_SAMPLE, KIND_REJECTED)):
        n += 1
        t_first, t_last = min(t_first, entry.t), max(t_last, entry.t)
        if entry.kind == KIND_REJECTED:
            reject(str(entry.data.get("kind")), str(entry.data.get("reason")))
            continue
        try:
            kind = wire.parse_key(entry.topic).kind.value
        except wire.WireError as exc:
            reject("key", exc.reason.value)
            continue
        if kind == wire.KeyKind.PROGRESS.value:  # copies of measurements, for `pac run`
            continue
        try:
            msg = foxglove.from_json(entry.topic, entry.data)
        except wire.WireError as exc:
            reject(kind, exc.reason.value)
            continue
        run_id = getattr(msg, "run", None)
        if run_id is None:
            continue  # an operator command without a run: in psi_cmd of the measurements
        r = runs.setdefault(run_id, _Run())
        if isinstance(msg, wire.Measurement):
            if msg.k in r.measurements:
                r.duplicates += 1
            else:
                r.measurements[msg.k] = msg
            if run_id not in order:
                order.append(run_id)
        elif isinstance(msg, wire.Truth):
            r.truth.setdefault(msg.k, msg)
        elif isinstance(msg, wire.FusionControl):
            r.controls.setdefault(msg.k, []).append(msg)
        elif isinstance(msg, wire.WorkerReport):
            r.theta.setdefault(msg.wid, dict(msg.theta))
        elif isinstance(msg, wire.Bank):
            r.banks.setdefault(msg.fid, {}).setdefault(msg.k, msg.slots)
            if msg.move is not None:
                r.moves.setdefault(msg.move.added.id, msg.move)
    counts = {kind: c for kind, c in sorted(rejected.items())}
    return runs, order, counts, n, (t_first, t_last)


def _initial_bank(r: _Run, sc: scenario_mod.Scenario | None) -> tuple[wire.BankSlot, ...]:
    """A moving bank's slots at tick 0: the scenario's, else its earliest recorded Bank's."""
    if sc is not None:
        return tuple(wire.BankSlot(id=h.id, J=h.J, C=h.C) for h in sc.hypotheses)
    first = min(((k, slots) for history in r.banks.values() for k, slots in history.items()),
                key=lambda e: e[0])
    return first[1]


def _hypotheses(r: _Run, sc: scenario_mod.Scenario | None) -> list[dict[str, Any]]:
    if sc is not None:
        return [{"id": h.id, "J": h.J, "C": h.C} for h in sc.hypotheses]
    if r.banks:
        return [{"id": s.id, "J": s.J, "C": s.C} for s in _initial_bank(r, None)]
    wids = set(r.theta)
    for cs in r.controls.values():
        for c in cs:
            wids.update(c.posterior, c.alive, c.missing)
    hyps = [{"id": w, "J": r.theta.get(w, {}).get("J"), "C": r.theta.get(w, {}).get("C")}
            for w in wids]
    if all(h["J"] is not None for h in hyps):
        return sorted(hyps, key=lambda h: (h["J"], h["id"]))
    return sorted(hyps, key=lambda h: h["id"])


def _segments(t: Array, J_true: Array, C_true: Array, posterior: Array,
              hyps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ``segments`` of §6 (:func:`pac.engine.outputs.segments`) over the recorded ticks;
    a moving bank's (``hyps`` empty) with no true hypothesis: no column is one throughout."""
    unknown = math.nan
    hyp_J = [unknown if h["J"] is None else h["J"] for h in hyps]
    hyp_C = [unknown if h["C"] is None else h["C"] for h in hyps]
    ids = [h["id"] for h in hyps]
    return [outputs.segment_entry(seg, t, ids)
            for seg in outputs.segments(J_true, C_true, posterior[0], hyp_J, hyp_C)]


def _slot_arrays(r: _Run, initial: tuple[wire.BankSlot, ...], k0: int,
                 applied: list[wire.FusionControl | None]
                 ) -> tuple[Array, NDArray[np.bool_], Array, dict[str, Array]]:
    """A moving bank's ``posterior`` and ``alive`` (S, N) per slot, ``x_hat`` (S, 3) and
    ``bank_J``, ``bank_C`` (1, S, N): each tick's columns the slots of the bank in force."""
    S, N = len(applied), len(initial)
    post, alive = np.full((S, N), math.nan), np.zeros((S, N), dtype=bool)
    x_hat, bank_J, bank_C = np.full((S, 3), math.nan), np.empty((S, N)), np.empty((S, N))
    for i, c in enumerate(applied):
        slots = r.slots_at(k0 + i, None if c is None else c.fid, initial)
        if len(slots) != N:
            raise ValueError(f"the bank of tick {k0 + i} has {len(slots)} slots, not {N}")
        bank_J[i], bank_C[i] = [s.J for s in slots], [s.C for s in slots]
        p, a, x = outputs.control_arrays(
            [s.id for s in slots], [None if c is None else (c.posterior, c.alive, c.x)],
            first_tick=k0 + i)
        post[i], alive[i], x_hat[i] = p[0], a[0], x[0]
    return post, alive, x_hat, {"bank_J": bank_J[None], "bank_C": bank_C[None]}


def _moves(r: _Run, dt: float) -> list[dict[str, Any]]:
    """``summary["bank"]["moves"]`` of docs/outputs.md (run 0), in the order decided."""
    return [{"run": 0, "k": m.k, "t_s": m.k * dt, "kind": m.kind, "index": m.index,
             "added": {"id": m.added.id, "J": m.added.J, "C": m.added.C},
             "retired": {"id": m.retired.id, "J": m.retired.J, "C": m.retired.C}}
            for m in sorted(r.moves.values(), key=lambda m: m.k)]


def _true_C(sc: scenario_mod.Scenario | None, k0: int, J_true: Array) -> Array:
    """C(k) of the recorded ticks k0, k0 + 1, ...: the scenario's where its J is the recorded
    truth's (a ``Truth`` carries J alone), else NaN (not known)."""
    S = J_true.shape[0]
    if sc is None:
        return np.full(S, math.nan)
    J_sc, C_sc = sc.with_duration((k0 + S) * sc.dt).true_parameters()
    return np.where(J_sc[k0:] == J_true, C_sc[k0:], math.nan)


def recording_to_arrays(path: str | Path, scenario: scenario_mod.Scenario | str | Path | None
                        = None, *, run: str | None = None
                        ) -> tuple[dict[str, Array], dict[str, Any]]:
    """The ``runs.npz`` arrays of docs/architecture.md §6 (M = 1) and a summary, rebuilt from a
    recording.

    Per tick k of the run (from its first to its last recorded measurement):

    * ``t, z, psi_cmd`` from measurement k; ``x_true, J_true`` from the truth of tick k;
    * ``u[0, k]``, applied over [k, k+1): ``u_applied`` of measurement k+1, else (last tick)
      the first control for k, else the held u(k−1);
    * the applied control of tick k is the first control for k whose ``u``, saturated by the
      scenario's ``u_max`` as the plant does, equals that (the first control for k when
      measurement k+1 is absent); ``posterior``, ``x_hat``,
      ``alive`` (S, H), ``fallback`` and ``applied_fid`` come from it. A tick without one
      is ``missed`` and, as in the plant's own record, a gap: NaN ``x_hat`` and
      ``posterior``, ``alive`` False (``summary["ticks_without_control"]`` counts them, with
      the ticks missing from the recording);
    * hypothesis order: the scenario's, else by θ's J (then id), else by id;
    * a moving bank (a recorded Bank, or the scenario's ``[bank] moving``): the columns are
      slots, as in the plant's record — ``posterior`` and ``alive`` per slot, ``bank_J`` and
      ``bank_C`` (1, S, N) the θ of slot n at tick k, from the Bank in force of the replica
      whose control was applied (the scenario's bank, else the first Bank, before any);
      ``summary["bank"]["moves"]`` every recorded move (docs/outputs.md);
    * ``summary["segments"]``: :func:`pac.engine.outputs.segments` of the truth's J and, where
      the scenario's J is the truth's, the scenario's C (a ``Truth`` carries J alone);
    * ``u_desired``: :func:`pac.engine.simulate.desired_control` when the scenario is known (the
      argument, else the recording's ``scenario.toml``) and the recording starts at tick 0
      with no gap; zeros otherwise (``summary["u_desired_known"]`` says which).

    Ticks missing from the recording get NaN (``summary["missing_ticks"]``).

    Parameters
    ----------
    path
        The MCAP file.
    scenario
        A :class:`~pac.core.scenario.Scenario`, or a name/path for :func:`pac.core.scenario.load`.
    run
        The run to rebuild; needed when the recording holds several (runs with a
        measurement), else its one run.

    Raises
    ------
    RecordingError
        No measurement (of ``run``), several runs and no ``run`` (naming them), or a
        recording that does not fit the scenario.
    """
    if isinstance(scenario, (str, Path)):
        sc: scenario_mod.Scenario | None = scenario_mod.load(scenario)
    else:
        sc = scenario if scenario is not None else recording_scenario(path)
    runs, order, rejected, n_samples, (t_first, t_last) = _collect(path)
    if not order:
        raise RecordingError(f"{path}: no valid measurement recorded")
    if run is None and len(order) > 1:
        raise RecordingError(f"{path}: {len(order)} runs recorded ({', '.join(order)}): "
                             f"choose one (pac figures --run RUN_ID)")
    run_id = order[0] if run is None else run
    if run_id not in runs or not runs[run_id].measurements:
        raise RecordingError(f"{path}: no measurement of run {run_id!r} (runs: {order})")
    r = runs[run_id]
    hyps = _hypotheses(r, sc)
    ids = [h["id"] for h in hyps]
    moving = bool(r.banks) or (sc is not None and sc.bank.moving)
    k0, k1 = min(r.measurements), max(r.measurements)
    S = k1 - k0 + 1
    nan = math.nan
    t = np.full(S, nan)
    z, u, psi, J_true = np.full(S, nan), np.full(S, nan), np.full(S, nan), np.full(S, nan)
    x_true = np.full((S, 3), nan)
    applied: list[wire.FusionControl | None] = []
    meas = r.measurements
    u_max = sc.u_max if sc is not None else None
    for i in range(S):
        k = k0 + i
        m = meas.get(k)
        if m is not None:
            t[i], z[i], psi[i] = m.t, m.z, m.psi_cmd
        tr = r.truth.get(k)
        if tr is not None:
            x_true[i], J_true[i] = tr.x, tr.J
        nxt = meas.get(k + 1)
        cands = r.controls.get(k, [])
        if nxt is not None:
            u[i] = nxt.u_applied
            chosen = next(
                (c for c in cands if model.saturate(c.u, u_max) == nxt.u_applied), None)
        else:
            chosen = cands[0] if cands else None
            if chosen is not None:
                u[i] = model.saturate(chosen.u, u_max)
            elif m is not None:
                u[i] = m.u_applied  # the plant holds u(k-1)
        applied.append(chosen)
    controls = [None if c is None else (c.posterior, c.alive, c.x) for c in applied]
    bank: dict[str, Array] = {}
    try:
        if not moving:
            post, alive, x_hat = outputs.control_arrays(ids, controls, first_tick=k0)
        else:
            post, alive, x_hat, bank = _slot_arrays(r, _initial_bank(r, sc), k0, applied)
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    missed = np.array([c is None for c in applied], dtype=bool)
    fallback = np.array([c is not None and c.fallback for c in applied], dtype=bool)
    fid = np.array(["" if c is None else c.fid for c in applied], dtype=object)
    missing_ticks = [k0 + i for i in range(S) if (k0 + i) not in meas]
    if missing_ticks:
        known = np.flatnonzero(np.isfinite(t))
        t = np.interp(np.arange(S), known, t[known])

    arrays: dict[str, NDArray[Any]] = {
        "t": t, "z": z[None], "u": u[None], "u_desired": np.zeros((1, S)),
        "x_true": x_true[None], "x_hat": x_hat[None], "posterior": post[None],
        "J_true": J_true, "psi_cmd": psi, "alive": alive, "missed": missed,
        "fallback": fallback, "applied_fid": fid.astype(str), **bank,
    }
    if sc is not None:
        dt = sc.dt
    else:
        dt = round(float(np.median(np.diff(t))), 12) if S > 1 else nan
    notes: list[str] = []
    u_desired_known = False
    if sc is not None:
        u_desired_known = _add_model(arrays, sc, k0, missing_ticks, notes)
    summary: dict[str, Any] = {
        "scenario": sc.name if sc is not None else "unknown",
        "engine": "distributed", "source": "recording", "recording": str(path),
        "run": run_id, "runs": order, "mc": 1, "steps": S, "dt_s": dt, "seed": None,
        "first_tick": k0, "hypotheses": hyps,
        "segments": _segments(t, J_true, _true_C(sc, k0, J_true), arrays["posterior"],
                              [] if moving else hyps),
        "missing_ticks": missing_ticks, "missed_ticks": int(missed.sum()),
        "fallback_ticks": int(fallback.sum()), "duplicate_measurements": r.duplicates,
        "rejected": rejected, "samples": n_samples,
        "recorded_s": max(0.0, t_last - t_first), "u_desired_known": u_desired_known,
        "notes": notes,
        **({"bank": {"moves": _moves(r, dt)}} if moving else {}),
    }
    summary["ticks_without_control"] = int((~outputs.control_ticks(x_hat[None])).sum())
    err2 = (x_true[:, 0] - x_hat[:, 0]) ** 2
    known = np.isfinite(err2)  # a control and the truth
    summary["heading_estimate_mse_deg2"] = float(np.mean(err2[known])) if known.any() else None
    summary["control_rms_error_vs_known_J_V"] = None
    if sc is not None and u_desired_known:
        # the same summary as `pac run` writes, from the same arrays
        from pac.engine.summary import summarize

        sc_s = sc if S == sc.steps else sc.with_duration(S * sc.dt)
        summary.update(summarize(sc_s, arrays, engine="distributed", mc=1, seed=0,
                                 wall_s=summary["recorded_s"]))
        summary["seed"] = None  # not carried by the protocol
    return arrays, summary


def _add_model(arrays: dict[str, Array], sc: scenario_mod.Scenario, k0: int,
               missing_ticks: list[int], notes: list[str]) -> bool:
    """Add u_desired and the model arrays of §6 when the recording fits the scenario."""
    from pac.engine import simulate

    S = arrays["t"].shape[0]
    if k0 != 0 or missing_ticks:
        notes.append("u_desired unknown: the recording does not start at tick 0 or has gaps")
        return False
    t_sc = np.arange(S) * sc.dt
    if not np.allclose(arrays["t"], t_sc, rtol=0.0, atol=1e-9 * sc.dt * max(S, 1)):
        raise RecordingError(f"the recording's tick times are not k·dt of scenario "
                             f"{sc.name!r} (dt = {sc.dt})")
    sc_s = sc if S == sc.steps else sc.with_duration(S * sc.dt)
    J_sc = sc_s.true_parameters()[0]
    if not np.allclose(arrays["J_true"], J_sc, rtol=1e-12, equal_nan=False):
        notes.append(f"u_desired unknown: the truth's J differs from scenario {sc.name!r}")
        return False
    if not np.array_equal(arrays["psi_cmd"], sc_s.psi_cmd()):
        notes.append("u_desired unknown: the heading command differs from the scenario's "
                     "schedule (operator commands)")
        return False
    arrays["u_desired"] = simulate.desired_control(sc_s, arrays["z"], arrays["u"])
    arrays.update(outputs.model_arrays(sc_s, simulate.reference_bank(sc_s)))
    return True
