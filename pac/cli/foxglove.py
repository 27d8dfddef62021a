"""Serve a running loop live to Foxglove over the Foxglove WebSocket protocol: the channels of
a `pac record` recording (docs/foxglove.md), as they arrive.

Every publication on pac/<vehicle>/** goes out on its key as JSON under its JSON Schema, with
the channels derived for plots (posterior per hypothesis, heading truth / estimate / command,
u and each worker's u_i, the fused and missing workers, missed ticks, latency, who is alive);
open ws://HOST:PORT in Foxglove ("Open connection", Foxglove WebSocket) and load
docs/foxglove-layout.json. With --run only that run's messages are served; without it the
derived channels follow the run of the latest measurement. It joins the loop as a zenoh client
of the run's hub (default: connect to tcp/127.0.0.1:7447), only subscribes, and holds the
liveliness token pac/<vehicle>/alive/monitor/foxglove-<pid> (with --secure:
.../monitor/<identity>). Ctrl-C (SIGINT) or SIGTERM ends it cleanly: the server stops and the
zenoh session is closed.

examples:
  pac foxglove
  pac foxglove --connect tcp/10.231.0.1:7447 --port 8766 --run r1
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pac import runtime, wire
from pac.bus import Bus, BusConfig, ZenohBus, open_when_answered
from pac.cli.args import CliError
from pac.core import scenario as scenario_mod
from pac.observe.foxglove import LoopChannels, Out
from pac.observe.recording import Recorder
from pac.runtime import option, positive_float

log = logging.getLogger("pac.foxglove")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


@dataclass(frozen=True)
class FoxgloveConfig:
    """``pac foxglove``: which loop, where to serve it, for how long; each field a command
    line gives with its ``pac foxglove`` option (:func:`pac.runtime.option`), the others from
    the network's options.

    Attributes
    ----------
    vehicle : serves ``pac/<vehicle>/**``.
    bus : how to join the mesh.
    token_id : the id of its token ``alive/monitor/<token_id>``
        (:func:`pac.runtime.observer_token_id`).
    """

    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    token_id: str = field(default_factory=lambda: f"foxglove-{os.getpid()}")
    host: str = option(DEFAULT_HOST, f"address of the WebSocket server (default {DEFAULT_HOST})")
    port: int = option(
        DEFAULT_PORT, f"port of the WebSocket server (default {DEFAULT_PORT}; 0: any free port)")
    #: None: every run, the derived channels following the latest
    run: str | None = option(
        None, "serve only this run's messages (default: every run)", metavar="RUN_ID")
    #: for its actuator limit (the ``/pac/missed`` verdicts) and its model's names and units
    #: (the derived channels; default the paper's)
    scenario: str | None = option(
        None, "the loop's scenario (built-in name or TOML path), for its actuator limit and "
              "its model's states, parameters and units", metavar="SCENARIO")
    #: None: until stopped
    duration: float | None = option(
        None, "stop after this many seconds (default: until Ctrl-C)", metavar="SECONDS",
        parse=positive_float)


class LiveSink:
    """The :class:`~pac.observe.recording.SampleSink` of the live server: each message of
    :class:`~pac.observe.foxglove.LoopChannels` logged on its channel of ``context``, the
    channel created (and advertised to clients) at its first message."""

    def __init__(self, context: Any, channels: LoopChannels) -> None:
        self.context = context
        self.channels = channels
        self.vehicle = channels.vehicle
        self.key_expr = wire.vehicle_expr(channels.vehicle)
        self.closed = False
        self._live: dict[str, Any] = {}  # topic -> foxglove.Channel

    def _log(self, outs: list[Out]) -> None:
        import foxglove

        for o in outs:
            channel = self._live.get(o.spec.topic)
            if channel is None:
                schema = foxglove.Schema(name=o.spec.schema_name, encoding="jsonschema",
                                         data=o.spec.schema_data)
                channel = self._live[o.spec.topic] = foxglove.Channel(
                    o.spec.topic, schema=schema, message_encoding="json",
                    context=self.context, metadata=o.spec.metadata)
            channel.log(o.data, log_time=o.t_ns)

    def add_sample(self, t_ns: int, key: str, payload: bytes) -> None:
        self._log(self.channels.on_sample(t_ns, key, bytes(payload)))
        for run in self.channels.take_new_runs():
            if self.channels.run is None:
                log.info("run %r on the bus: the derived channels follow the latest run", run)
            elif run != self.channels.run:
                log.info("leaving out run %r (serving run %r only)", run, self.channels.run)

    def add_liveliness(self, t_ns: int, key: str, alive: bool) -> None:
        self._log(self.channels.on_liveliness(t_ns, key, alive))

    def close(self, extra: dict[str, str] | None = None) -> None:
        """Unadvertise every channel. Idempotent."""
        if self.closed:
            return
        self.closed = True
        for channel in self._live.values():
            channel.close()


def main(cfg: FoxgloveConfig, stop: threading.Event, *,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus,
         ready: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set or ``cfg.duration`` has passed; the server is always
    stopped and the session closed. ``ready`` is set once the subscriber is declared."""
    import foxglove

    sc = scenario_mod.load(cfg.scenario) if cfg.scenario is not None else None
    end = None if cfg.duration is None else time.monotonic() + cfg.duration
    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"pac {cfg.vehicle}", host=cfg.host,
                                       port=cfg.port, context=context)
    except RuntimeError as exc:
        raise CliError(f"cannot serve on {cfg.host}:{cfg.port}: {exc}") from None
    try:
        sink = LiveSink(context, LoopChannels(cfg.vehicle, run=cfg.run,
                                              u_max=None if sc is None else sc.u_max,
                                              model=None if sc is None else sc.model))
        # served at once: Foxglove may connect while the observer waits for the run's hub
        print(f"serving {sink.key_expr}{'' if cfg.run is None else f' (run {cfg.run})'} "
              f"on ws://{cfg.host}:{server.port}", flush=True)
        opened = open_when_answered(cfg.bus, stop, bus_factory)
        if opened is None:
            return 0
        with opened as bus, Recorder(bus, sink) as rec:
            # announced after the subscriber (declarations travel in order)
            bus.declare_token(wire.alive_key(cfg.vehicle, wire.ROLE_MONITOR, cfg.token_id))
            if ready is not None:
                ready.set()
            while not stop.is_set() and (end is None or time.monotonic() < end):
                left = 0.1 if end is None else max(0.0, min(0.1, end - time.monotonic()))
                rec.pump(left)
            if rec.dropped:
                log.warning("%d samples dropped (the queue was full)", rec.dropped)
    finally:
        server.stop()
        log.info("stopped serving")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_options(p, FoxgloveConfig, first=False)
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "foxglove")
    net = runtime.network(args)
    cfg = FoxgloveConfig(vehicle=net.vehicle, bus=runtime.bus_config(net),
                         token_id=runtime.observer_token_id(net, "foxglove"),
                         **runtime.read_options(args, FoxgloveConfig))
    return main(cfg, runtime.stop_on_signals())
