"""Writing a recording (the file layout of :mod:`pac.observe.recording`): the MCAP format's
constants, :class:`RecordingError`, :func:`is_recording` and :class:`RecordingWriter`, which
turns received samples and liveliness events into the file's channels."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Final

from mcap.writer import CompressionType, Writer

from pac import files, wire
from pac.core.scenario import ModelFamily
from pac.observe import foxglove
from pac.observe.foxglove import LoopChannels, Out

log = logging.getLogger("pac.record")

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
METADATA_NAME: Final = "pac.recording"
SCENARIO_ATTACHMENT: Final = "scenario.toml"
#: Attachments ``model/<path>``: the files the scenario's model names (its factory's, its
#: truth's), by their path relative to the scenario (:func:`pac.core.family.model_files`).
MODEL_ATTACHMENT_PREFIX: Final = "model/"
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
    model
        The scenario's model, for the names and units of the channels (default: the
        paper's; :func:`~pac.observe.foxglove.model_channels`).
    """

    def __init__(self, out: str | Path | IO[bytes], *, vehicle: str = wire.DEFAULT_VEHICLE,
                 key_expr: str | None = None, run: str | None = None,
                 u_max: float | None = None, model: ModelFamily | None = None) -> None:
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
        self.channels = LoopChannels(vehicle, run=run, u_max=u_max, model=model)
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

    def add_scenario(self, text: str, model_files: Mapping[str, bytes] | None = None
                     ) -> None:
        """Attach the loop's scenario TOML (``scenario.toml``) and the files its model names
        (``model/<path>``, :func:`pac.core.family.model_files`), so that the recording
        rebuilds its model with no other file."""
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=SCENARIO_ATTACHMENT,
                                    media_type="application/toml", data=text.encode())
        for name, data in (model_files or {}).items():
            self._writer.add_attachment(create_time=now, log_time=now,
                                        name=MODEL_ATTACHMENT_PREFIX + name,
                                        media_type="text/x-python", data=data)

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
