"""The recorder role (``pac record``, docs/architecture.md §7): :class:`Recorder` records a
bus into a :class:`SampleSink` (a :class:`~pac.observe.recording_writer.RecordingWriter`, or
``pac foxglove``'s live server), and :func:`main` runs a recording session until stopped."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import Protocol

from pac import wire
from pac.bus import Bus, BusConfig, EventQueue, Handle, ZenohBus, open_when_answered
from pac.core import family
from pac.core import scenario as scenario_mod
from pac.observe.recording_writer import FLUSH_PERIOD_S, RecordingWriter
from pac.runtime import option, positive_float

log = logging.getLogger("pac.record")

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
    """``pac record``: where to write, what to record, for how long; each field a command
    line gives with its ``pac record`` option (:func:`pac.runtime.option`), the others from
    the network's options.

    Attributes
    ----------
    vehicle : records ``pac/<vehicle>/**``.
    bus : how to join the mesh.
    token_id : the id of its token ``alive/recorder/<token_id>``
        (:func:`pac.runtime.observer_token_id`).
    """

    out: Path = option(help="the MCAP file to write (its directory is created)",
                       metavar="FILE")
    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    token_id: str = field(default_factory=lambda: f"recorder-{os.getpid()}")
    #: None: until stopped
    duration: float | None = option(
        None, "stop after this many seconds (default: until Ctrl-C)", metavar="SECONDS",
        parse=positive_float)
    #: its actuator limit judges the ``/pac/missed`` channel
    scenario: str | None = option(
        None, "the loop's scenario (built-in name or TOML path), attached to the file; its "
              "model names the derived channels", metavar="SCENARIO")
    liveliness: bool = option(True, "do not record the liveliness tokens",
                              flag="--no-liveliness")
    #: None: every run, a run after the first warned of
    run: str | None = option(
        None, "record only this run's messages (default: every run, warned of)",
        metavar="RUN_ID")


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
    sc = scenario_mod.load(cfg.scenario) if cfg.scenario is not None else None
    end = None if cfg.duration is None else time.monotonic() + cfg.duration
    writer = RecordingWriter(cfg.out, vehicle=cfg.vehicle, run=cfg.run,
                             u_max=None if sc is None else sc.u_max,
                             model=None if sc is None else sc.model)
    dropped = 0
    try:
        if text is not None:
            writer.add_scenario(text, None if sc is None else family.model_files(sc.model))
        opened = open_when_answered(cfg.bus, stop, bus_factory)
        if opened is None:
            return RecordStats()  # stopped before the hub answered: an empty recording
        with opened as bus, Recorder(bus, writer, liveliness=cfg.liveliness) as rec:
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
