"""What every long-running ``pac`` process shares: bus options on the command line, logging,
and a stop event set by SIGINT/SIGTERM (docs/architecture.md §7: typed ``main(config)``, clean
shutdown,
sessions always closed)."""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType

from pac import wire
from pac.bus import BusConfig, security

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
SECURE_DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"  # the default endpoint with --secure


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("network")
    g.add_argument("--vehicle", default=wire.DEFAULT_VEHICLE,
                   help="key prefix pac/<vehicle> (default %(default)s)")
    g.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:0 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="EP",
                   help=f"zenoh endpoint to connect to, e.g. {DEFAULT_ENDPOINT} (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a zenoh json5 config applied first (TLS, access control, ...)")
    g.add_argument("--fusion-ids", type=id_list, default=None, metavar="FID,...",
                   help="the run's fusion replicas, e.g. a,b: the plant applies controls only "
                        "from these, workers and replicas hand off only from these (default: "
                        "any replica)")
    g.add_argument("--log-level", default="INFO", help="logging level (default %(default)s)")
    # security profile (pac/bus/security.py)
    g.add_argument("--secure", metavar="DIR", type=Path, default=None,
                   help="mutual TLS + access control with the certificates of DIR (`pac "
                        "certs`); every endpoint must then be tls/HOST:PORT")
    g.add_argument("--identity", metavar="NAME", default=None,
                   help="with --secure: the certificate to present (default: from the role, "
                        "e.g. plant, worker-j1, fusion-a, observer)")


def id_list(text: str) -> tuple[str, ...]:
    """``a,b`` -> ``("a", "b")``: distinct protocol ids (an argparse type)."""
    ids = tuple(t.strip() for t in text.split(",") if t.strip())
    try:
        for i in ids:
            wire.vehicle_prefix(i)  # the id syntax of a key chunk
    except wire.WireError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if not ids or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated ids, got {text!r}")
    return ids


def bus_config(args: argparse.Namespace) -> BusConfig:
    """Peer on explicit endpoints, multicast scouting off. With neither --listen nor --connect
    the process connects to the default endpoint (tls/... with --secure)."""
    secure = getattr(args, "secure", None) is not None
    default = SECURE_DEFAULT_ENDPOINT if secure else DEFAULT_ENDPOINT
    listen = tuple(args.listen)
    connect = tuple(args.connect) or (() if listen else (default,))
    if not listen and connect:
        listen = (connect[0].rsplit(":", 1)[0] + ":0",)  # reachable by gossip
    return apply_security(args, BusConfig(listen=listen, connect=connect,
                                          base_file=args.zenoh_config))


def identity(args: argparse.Namespace) -> str:
    """--identity, else the role's: plant, worker-<--id>, fusion-<--id>, router, observer."""
    if getattr(args, "identity", None):
        return str(args.identity)
    command = getattr(args, "command", None)
    ident = getattr(args, "wid", None) or getattr(args, "fid", None)
    return security.identity_for(command or security.OBSERVER, ident)


def apply_security(args: argparse.Namespace, cfg: BusConfig) -> BusConfig:
    """``cfg`` in the security profile if --secure was given (else unchanged)."""
    if getattr(args, "secure", None) is None:
        return cfg
    return security.secure(cfg, args.secure, identity(args), args.vehicle)


def setup_logging(level: str, name: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO), stream=sys.stderr,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
    )
    return logging.getLogger(name)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the process then shuts down cleanly)."""
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


class RateLimitedLog:
    """Log lines of one kind at most once per ``interval`` seconds, saying how many were left
    out in between: a flood of bad data must not become a flood of log."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0) -> None:
        self.logger, self.interval = logger, interval
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def log(self, level: int, kind: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) < self.interval:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        self._last[kind] = now
        if held:
            msg += f" (and {held} more like it in the last {self.interval:g} s)"
        self.logger.log(level, msg, *args)

    def warning(self, kind: str, msg: str, *args: object) -> None:
        self.log(logging.WARNING, kind, msg, *args)
