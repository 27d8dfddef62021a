"""Run a Zenoh router (zenoh's own router mode) for deployments that want one: peers and
clients connect to it; it routes between them and holds the liveliness of the processes
attached to it. `pac run --router` holds its endpoint with one (its own hub is a router
otherwise); the example manifests need none.

example:
  pac router --listen tcp/10.231.0.1:7446 --connect tcp/10.231.0.2:7446
"""

from __future__ import annotations

import argparse

from pac import runtime
from pac.bus import ZenohBus


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    log = runtime.setup_logging(args.log_level, "router")
    cfg = runtime.router_config(args)
    stop = runtime.stop_on_signals()
    with ZenohBus(cfg.session()):
        log.info("router up on %s", ", ".join(cfg.bus.listen))
        while not stop.wait(0.5):
            pass
    log.info("router stopped")
    return 0
