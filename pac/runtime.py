"""What every long-running ``pac`` process shares: the loop it serves (:class:`LoopRef`; a
router's :class:`RouterConfig`), the command-line options common to them (:class:`Network`),
built and read here,
and each role's own options derived from its config's fields (:func:`option`: a field's flag,
help and default written once, read by :func:`add_options`, :func:`read_options` and
:func:`options_argv`), so that ``pac run``, launch manifests and the ``pac`` commands give a
process the same config; logging, and a stop event set by SIGINT/SIGTERM
(docs/architecture.md §7: typed ``main(config)``, clean shutdown, sessions always closed)."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import types
import typing
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import MISSING, Field, dataclass, field, fields
from functools import cache
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal

import msgspec.structs

from pac import files, wire
from pac.bus import BusConfig, security
from pac.core import checks
from pac.core import scenario as scenario_mod
from pac.core.scenario import Scenario

#: zenoh's own port, where a run's hub listens unless told (``pac run``, a manifest's host)
DEFAULT_PORT: Final = 7447
DEFAULT_ENDPOINT: Final = f"tcp/127.0.0.1:{DEFAULT_PORT}"
SECURE_DEFAULT_ENDPOINT: Final = f"tls/127.0.0.1:{DEFAULT_PORT}"  # the default with --secure


@dataclass(frozen=True)
class LoopRef:
    """Which loop a process serves and how it reaches it.

    Attributes
    ----------
    scenario : what every process of the loop loads (the same file and duration).
    run_id : carried by every message of the run; a message of another run is rejected.
    vehicle : the key prefix ``pac/<vehicle>``.
    bus : this process's own session: its endpoints (``listen``, ``connect``) and zenoh file.
    fusion_ids : the run's fusion replicas (controls, states and hand-offs only from these;
        None: any replica).
    secure : the security profile's certificates (``pac certs``): the session is opened in the
        profile (:meth:`session`), presenting ``identity`` or, by default, the role's.
    """

    scenario: Scenario
    run_id: str
    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    fusion_ids: tuple[str, ...] | None = None
    secure: Path | None = None
    identity: str | None = None

    @property
    def slot_keys(self) -> bool:
        """Whether a worker's keys and certificate name its slot (``s<index>``) rather than its
        hypothesis: a moving bank in the security profile, whose newcomers' ids nobody knows
        up front (docs/security.md §12, docs/protocol.md §6.9)."""
        return self.secure is not None and self.scenario.bank.moving

    @property
    def worker_key_ids(self) -> list[str]:
        """The ids in the keys of the bank's workers at tick 0 (``wire.worker_key_ids``)."""
        return wire.worker_key_ids(self.scenario.hypothesis_ids, self.slot_keys)

    def session(self, role_identity: str) -> BusConfig:
        """The session to open: ``bus``, in the security profile if ``secure``."""
        if self.secure is None:
            return self.bus
        return security.secure(self.bus, self.secure, self.identity or role_identity,
                               self.vehicle)


def write_stats(path: Path | None, rejected: wire.RejectCounter,
                measurements: wire.RejectCounter) -> None:
    """A service's refusals at its exit, to ``path`` (``--stats``; None: nowhere): ``rejected``,
    every input it refused, and ``refused_measurements``, the plant's measurements among
    them, each by reason (docs/outputs.md "loop": ``services_rejected``,
    ``refused_measurements``). A failure to write is logged, never raised: the loop's
    outputs do not depend on it."""
    if path is None:
        return
    stats = {"rejected": rejected.snapshot(), "refused_measurements": measurements.snapshot()}
    try:
        files.write_text(path, json.dumps(stats, sort_keys=True))
    except OSError as exc:
        logging.getLogger("pac").warning("%s: cannot write the service's statistics: %s",
                                         path, exc)


#: The loop's pace when a command line gives none: real time at 1 × dt, for the plant and the
#: fusion replicas alike, as ``pac run`` and launch manifests (docs/deploy.md §1).
DEFAULT_SPEED = 1.0


def add_pace_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup,
                       lockstep_help: str, speed_help: str,
                       default: float = DEFAULT_SPEED) -> None:
    """``--lockstep`` or ``--speed X`` (``default``: :data:`DEFAULT_SPEED`), which :func:`pace`
    reads: the loop's pace, in the same options for every command that sets or follows it
    (``pac plant``, ``pac fusion``, ``pac run``, ``pac demo``), each with its own help."""
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help=lockstep_help)
    mode.add_argument("--speed", type=positive_float, default=default, metavar="X",
                      help=f"{speed_help} (default %(default)s)")


def pace(args: argparse.Namespace) -> float | None:
    """The speed :func:`add_pace_arguments` parsed: None in lockstep."""
    speed: float | None = None if args.lockstep else args.speed
    return speed


def pace_argv(speed: float | None) -> list[str]:
    """What :func:`pace` reads back as ``speed``."""
    return ["--lockstep"] if speed is None else ["--speed", repr(speed)]


def pace_name(speed: float | None) -> str:
    """The pace as a run's summary names it (``loop.mode``: docs/outputs.md)."""
    return "lockstep" if speed is None else f"realtime x{speed:g}"


# ---------------------------------------------------------------------------------------------
# a role config's options, derived from its fields


@dataclass(frozen=True)
class Option:
    """How a field of a config (a role's ``PlantConfig``, ``WorkerConfig``, ``FusionConfig``;
    ``pac run``'s ``RunConfig``; the network's :class:`Network`) is given on its command
    line: ``--flag VALUE`` (``--field-name`` unless ``flag`` says), a switch for a bool
    (``--no-<flag>`` when its default is true: ``flag`` names it), the loop's pace
    (``kind="pace"``: :func:`add_pace_arguments`) or the scenario (``kind="scenario"``:
    :func:`add_scenario_arguments`); ``kind="command"``: the command reads and writes it
    itself. The field's default is the option's (a command may give its own:
    :func:`add_options`' ``defaults``); :func:`add_options`, :func:`read_options` and
    :func:`options_argv` are the three ways through it, so that a field is written once
    (docs/architecture.md §2).

    ``parse`` turns the text into the value while argparse reads it (its errors are usage
    errors), ``read`` after it (its ValueError names the field: a θ); ``text`` is the value
    as the command line writes it. ``repeat``: the flag once per entry of a tuple field;
    ``positional``: an argument without a flag, always given; ``always``: written even at
    its default; ``first``: before the scenario, with the role's
    identity."""

    help: str
    flag: str = ""
    metavar: str | None = None
    parse: Callable[[str], Any] | None = None
    read: Callable[[str], Any] | None = None
    text: Callable[[Any], str] = str
    repeat: bool = False
    positional: bool = False
    always: bool = False
    first: bool = False
    kind: Literal["value", "pace", "scenario", "command"] = "value"
    lockstep_help: str = ""


_OPTION: Final = "pac.option"


def option(default: Any = MISSING, help: str = "", **kw: Any) -> Any:
    """A role config's field with its command-line :class:`Option` (``default``: none, the
    field is required)."""
    return field(default=default, metadata={_OPTION: Option(help, **kw)})


_DRAWN: Final = "pac.drawn"


def drawn(**kw: Any) -> Any:
    """A config's field that no command line carries: each start draws it afresh (a run id,
    free ports), so :func:`options_argv` does not refuse it for differing from its default."""
    return field(metadata={_DRAWN: True}, **kw)


def options(cls: type) -> list[tuple[Field[Any], Option]]:
    """``cls``'s fields that have an :class:`Option`, in order."""
    return [(f, f.metadata[_OPTION]) for f in fields(cls) if _OPTION in f.metadata]


def _flag(f: Field[Any], opt: Option) -> str:
    return opt.flag or "--" + f.name.replace("_", "-")


def option_of(cls: type, name: str) -> Option:
    """The :class:`Option` of ``cls``'s field ``name``."""
    (opt,) = [opt for f, opt in options(cls) if f.name == name]
    return opt


def _flag_of(cls: type, name: str) -> str:
    """The flag of ``cls``'s field ``name``."""
    ((f, opt),) = [(f, opt) for f, opt in options(cls) if f.name == name]
    return _flag(f, opt)


@cache
def _types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _value_type(tp: Any) -> Any:
    """``X`` of ``X | None``."""
    arms = [a for a in typing.get_args(tp) if a is not type(None)]
    return arms[0] if typing.get_origin(tp) in (typing.Union, types.UnionType) and len(
        arms) == 1 else tp


def add_options(p: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *,
                first: bool, defaults: Mapping[str, Any] | None = None,
                skip: Collection[str] = ()) -> None:
    """An argparse option per field of ``cls`` with an :class:`Option` (those given ``first``
    or the others, but the fields named in ``skip``), its default the field's (or the
    command's own, in ``defaults``) and its help the option's."""
    for f, opt in options(cls):
        if opt.first != first or opt.kind == "command" or f.name in skip:
            continue
        default = (defaults or {}).get(f.name, f.default)
        if opt.kind == "pace":  # no option given: real time (a replica's field says lockstep)
            add_pace_arguments(p, lockstep_help=opt.lockstep_help, speed_help=opt.help,
                               default=DEFAULT_SPEED if default is None else default)
            continue
        if opt.kind == "scenario":
            add_scenario_arguments(p, duration_help=opt.help,
                                   default=None if default is MISSING else default)
            continue
        tp = _value_type(_types(cls)[f.name])
        if opt.positional:
            p.add_argument(f.name, metavar=opt.metavar, type=opt.parse or tp, help=opt.help)
            continue
        kw: dict[str, Any] = {"dest": f.name, "help": opt.help}
        if default is MISSING:
            kw["required"] = True
        else:
            kw["default"] = list(default) if opt.repeat else default
        if tp is bool:
            p.add_argument(_flag(f, opt), action="store_false" if default else "store_true",
                           **kw)
            continue
        if opt.repeat:
            tp = typing.get_args(tp)[0]
        parse = opt.parse or (str if opt.read is not None else tp)
        p.add_argument(_flag(f, opt), type=parse, metavar=opt.metavar,
                       action="append" if opt.repeat else "store", **kw)


def add_option(p: argparse.ArgumentParser, cls: type, name: str) -> None:
    """The option of ``cls``'s field ``name`` alone (:func:`add_options`), for a command that
    takes it and none of the others."""
    add_options(p, cls, first=option_of(cls, name).first,
                skip=[f.name for f, _ in options(cls) if f.name != name])


def read_options(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of ``cls`` with an :class:`Option` as :func:`add_options` parsed them
    (``kind="command"``: left to the role's command; a field the command's parser left out,
    its ``skip``, keeps its default)."""
    out: dict[str, Any] = {}
    for f, opt in options(cls):
        if opt.kind == "pace":
            out[f.name] = pace(args)
        elif opt.kind == "scenario":
            out[f.name] = scenario_mod.load(args.scenario, args.duration)
        elif opt.kind != "command" and hasattr(args, f.name):
            value = getattr(args, f.name)
            if opt.repeat:
                value = tuple(value)
            out[f.name] = opt.read(value) if opt.read is not None and value is not None \
                else value
    return out


def options_argv(cfg: Any, *, first: bool) -> list[str]:
    """What :func:`add_options` reads back as ``cfg``'s fields (those given ``first`` or the
    others): a field at its default is left out unless its option is ``always`` written.
    ValueError for a field of no option that is not its default: the child would not get
    it."""
    out: list[str] = []
    for f, opt in options(type(cfg)):
        if opt.first == first and opt.kind != "command":
            out += _field_argv(cfg, f, opt)
    if not first:
        _check_carried(cfg)
    return out


def _field_argv(cfg: Any, f: Field[Any], opt: Option) -> list[str]:
    value = getattr(cfg, f.name)
    if opt.kind == "pace":
        return pace_argv(value)
    if opt.kind == "scenario":
        return scenario_argv(value)
    if opt.positional:
        return [opt.text(value)]
    if isinstance(value, bool):
        return [_flag(f, opt)] if value != f.default else []
    if opt.repeat:
        return [a for v in value for a in (_flag(f, opt), opt.text(v))]
    if value != f.default or opt.always:
        return [_flag(f, opt), opt.text(value)]
    return []


def _check_carried(cfg: Any) -> None:
    """ValueError when a field that has no option (but the loop, and what each start draws
    afresh: :func:`drawn`) is not its default."""
    for f in fields(cfg):
        if f.name != "loop" and _OPTION not in f.metadata and _DRAWN not in f.metadata \
                and getattr(cfg, f.name) != f.default:
            raise ValueError(f"{type(cfg).__name__}.{f.name} = {getattr(cfg, f.name)!r}: its "
                             f"command line has no option for it (default {f.default!r})")


def add_role_arguments(p: argparse.ArgumentParser, cls: type) -> None:
    """A role's options (:func:`add_options`: its identity first), then the loop's
    (:func:`add_loop_arguments`)."""
    add_options(p, cls, first=True)
    add_options(p, cls, first=False)
    add_loop_arguments(p)


def role_argv(role: str, cfg: Any, who: Sequence[str] = ()) -> list[str]:
    """``ROLE [WHO] [first options] SCENARIO ... [options] [network]``: what
    :func:`add_role_arguments` parses back into ``cfg`` (``who``: what the role's command
    writes itself, as a worker's ``--id``)."""
    return [role, *who, *options_argv(cfg, first=True),
            *loop_argv(cfg.loop, options_argv(cfg, first=False))]


def stats_option(*, first: bool = False) -> Any:
    """``--stats FILE``: where :func:`write_stats` writes the service's refusals."""
    return option(None, "at exit, write the refusals by reason (every input, and the plant's "
                        "measurements) to this JSON file (pac run's summary)", metavar="FILE",
                  first=first)


# ---------------------------------------------------------------------------------------------
# argument types


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def id_list(text: str) -> tuple[str, ...]:
    """``a,b`` -> ``("a", "b")``: distinct ids (:func:`pac.core.checks.identifier`; an
    argparse type)."""
    ids = tuple(t.strip() for t in text.split(",") if t.strip())
    try:
        for i, ident in enumerate(ids):
            checks.identifier(ident, f"[{i}]")
    except checks.FieldError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if not ids or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated ids, got {text!r}")
    return ids


# ---------------------------------------------------------------------------------------------
# the network options: every process's and observer's, and the router's


@dataclass(frozen=True)
class Network:
    """The network options of every ``pac`` command that joins a loop: its roles (plant,
    worker, fusion), ``pac router`` and the observers (``pac monitor``, ``pac record``,
    ``pac foxglove``), each field with its option (:func:`option`), in their help's order;
    :func:`add_bus_arguments` adds them, :func:`network` reads them back. A role's session is
    :func:`network_config`, an observer's :func:`bus_config`, a router's
    :attr:`RouterConfig.bus`."""

    vehicle: str = option(wire.DEFAULT_VEHICLE, "key prefix pac/<vehicle> (default %(default)s)")
    listen: tuple[str, ...] = option(
        (), "zenoh endpoint to listen on, e.g. tcp/127.0.0.1:0 (repeatable)", metavar="EP",
        repeat=True)
    connect: tuple[str, ...] = option(
        (), f"zenoh endpoint to connect to, e.g. {DEFAULT_ENDPOINT} (repeatable)", metavar="EP",
        repeat=True)
    gossip: bool = option(
        True, "peers meet only through their --connect endpoints, none learnt by gossip (pac "
              "run's loop: docs/architecture.md §9)", flag="--no-gossip")
    zenoh_config: str | None = option(
        None, "a zenoh json5 config applied first (TLS, access control, ...)", metavar="FILE")
    fusion_ids: tuple[str, ...] | None = option(
        None, "the run's fusion replicas, e.g. a,b: the plant applies controls only from "
              "these, workers and replicas hand off only from these (default: any replica)",
        metavar="FID,...", parse=id_list, text=",".join)
    log_level: str = option("INFO", "logging level (default %(default)s)")
    # the security profile (pac/bus/security.py)
    secure: Path | None = option(
        None, "mutual TLS + access control with the certificates of DIR (`pac certs`); every "
              "endpoint must then be tls/HOST:PORT", metavar="DIR")
    identity: str | None = option(
        None, "with --secure: the certificate to present (default: from the role, e.g. "
              "plant, worker-j1, fusion-a, observer)", metavar="NAME")

    @classmethod
    def of(cls, bus: BusConfig, **kw: Any) -> Network:
        """The options that give ``bus``'s endpoints, gossip and zenoh file (``kw``: the
        others). ValueError for a session they cannot give (another lease, ...; its mode is
        the command's)."""
        bare = msgspec.structs.replace(bus, mode="peer", listen=(), connect=(), base_file=None,
                                       gossip_scouting=True)
        if bare != BusConfig():
            raise ValueError(f"{bus}: a command line gives only its endpoints (listen, and "
                             f"connect unless it listens), gossip and a zenoh file")
        return cls(listen=bus.listen, connect=bus.connect, gossip=bus.gossip_scouting,
                   zenoh_config=bus.base_file, **kw)


#: The session's options in the order a command line writes them, after the role's own.
_SESSION_ARGV: Final = ("gossip", "secure", "identity", "zenoh_config", "listen", "connect")


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The :class:`Network` options, as the group ``network``."""
    add_options(p.add_argument_group("network"), Network, first=False)


def network(args: argparse.Namespace) -> Network:
    """The :class:`Network` options :func:`add_bus_arguments` parsed."""
    return Network(**read_options(args, Network))


def fields_argv(cfg: Any, names: Sequence[str]) -> list[str]:
    """The options of ``cfg``'s fields ``names``, in that order (:func:`options_argv`'s
    rules: a field at its default is left out unless its option is ``always`` written)."""
    opts = dict((f.name, (f, opt)) for f, opt in options(type(cfg)))
    return [a for name in names for a in _field_argv(cfg, *opts[name])]


def _endpoints(listen: Sequence[str], connect: Sequence[str], secure: bool, gossip: bool = True
               ) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """With neither listen nor connect endpoints a process connects to the default endpoint
    (:func:`default_endpoint`); with gossip, one that only connects also listens on an
    ephemeral port of its first connect endpoint's host (reachable by gossip). Without gossip
    nobody could learn such a port, so none is added."""
    listen, connect = tuple(listen), tuple(connect) or (() if listen else
                                                        (default_endpoint(secure),))
    if gossip and not listen and connect:
        listen = (connect[0].rsplit(":", 1)[0] + ":0",)
    return listen, connect


def default_endpoint(secure: bool) -> str:
    """The run's hub when no endpoint is given: :data:`DEFAULT_ENDPOINT`, its tls twin
    :data:`SECURE_DEFAULT_ENDPOINT` in the security profile."""
    return SECURE_DEFAULT_ENDPOINT if secure else DEFAULT_ENDPOINT


def network_config(net: Network) -> BusConfig:
    """A peer on the endpoints of the command line, multicast scouting off (the security
    profile is not applied: see :meth:`LoopRef.session`, :func:`bus_config`)."""
    listen, connect = _endpoints(net.listen, net.connect, net.secure is not None, net.gossip)
    return BusConfig(listen=listen, connect=connect, base_file=net.zenoh_config,
                     gossip_scouting=net.gossip)


def bus_config(net: Network) -> BusConfig:
    """An observer's session (``pac monitor``, ``pac record``, ``pac foxglove``): a client of
    the --connect endpoints (the run's hub, a router: every key of the loop reaches it there;
    docs/protocol.md §10), or with --listen a peer (:func:`network_config`); in the security
    profile as ``observer`` (or --identity) with --secure."""
    cfg = network_config(net)
    if not net.listen:
        cfg = BusConfig(mode="client", connect=cfg.connect, base_file=cfg.base_file)
    if net.secure is None:
        return cfg
    return security.secure(cfg, net.secure, net.identity or security.OBSERVER, net.vehicle)


def observer_token_id(net: Network, name: str) -> str:
    """The id of an observer's liveliness token (``alive/<role>/<id>``): with --secure its
    identity (``observer`` or --identity), the one token id the access control lets that
    identity declare (pac/bus/security.py); else ``<name>-<pid>``."""
    if net.secure is not None:
        return str(net.identity or security.OBSERVER)
    return f"{name}-{os.getpid()}"


def bus_argv(bus: BusConfig, secure: Path | None = None, identity: str | None = None
             ) -> list[str]:
    """The network and security options that :func:`network_config` (and
    :meth:`LoopRef.session`) turn back into ``bus``. ValueError for a session the command line
    cannot give: a field other than the endpoints and the zenoh file, or endpoints that
    :func:`network_config` would fill in."""
    net = Network.of(bus, secure=secure, identity=identity)
    if bus.mode != "peer" or _endpoints(bus.listen, bus.connect, secure is not None,
                                        bus.gossip_scouting) != (bus.listen, bus.connect):
        raise ValueError(f"{bus}: a process's command line gives only its endpoints (listen, "
                         f"and connect unless it listens), gossip and a zenoh file")
    return fields_argv(net, _SESSION_ARGV)


# ---------------------------------------------------------------------------------------------
# the loop's options: plant, workers, fusion replicas


def add_scenario_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup,
                           duration_help: str, default: str | None = None) -> None:
    """SCENARIO (``default``: optional, this one) and ``--duration SECONDS``: the scenario
    every process of a loop loads (:func:`scenario_argv` writes it)."""
    where = "built-in name (sim1, sim2) or TOML path"
    if default is None:
        p.add_argument("scenario", metavar="SCENARIO", help=where)
    else:
        p.add_argument("scenario", metavar="SCENARIO", nargs="?", default=default,
                       help=where + " (default %(default)s)")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS", help=duration_help)


def add_loop_arguments(p: argparse.ArgumentParser) -> None:
    """SCENARIO, --run, --duration and the network options (:func:`loop_ref` reads them)."""
    p.add_argument("--run", required=True, dest="run_id",
                   help="run id shared by every process of the loop")
    add_scenario_arguments(
        p, duration_help="override the scenario's length (every process of the loop the same)")
    add_bus_arguments(p)


def loop_ref(args: argparse.Namespace) -> LoopRef:
    net = network(args)
    return LoopRef(scenario=scenario_mod.load(args.scenario, args.duration),
                   run_id=args.run_id, vehicle=net.vehicle, bus=network_config(net),
                   fusion_ids=net.fusion_ids, secure=net.secure, identity=net.identity)


def loop_argv(loop: LoopRef, options: Sequence[str] = ()) -> list[str]:
    """``SCENARIO [--duration S] --run ID --vehicle V [--fusion-ids F] OPTIONS`` and the
    network options: what :func:`add_loop_arguments` parses back into ``loop``."""
    net = Network(vehicle=loop.vehicle, fusion_ids=loop.fusion_ids)
    return [*scenario_argv(loop.scenario), "--run", loop.run_id,
            _flag_of(Network, "vehicle"), loop.vehicle, *fields_argv(net, ("fusion_ids",)),
            *options, *bus_argv(loop.bus, loop.secure, loop.identity)]


def scenario_argv(sc: Scenario) -> list[str]:
    """How a child process loads the same scenario: its file (or built-in name) and, if it
    differs from the file's, the duration. ValueError for a scenario changed since it was
    loaded (a child would load the file)."""
    spec = sc.source.removeprefix("builtin:")
    if not spec:
        raise ValueError(f"scenario {sc.name!r} has no file: write it to TOML to run it")
    base = scenario_mod.load(spec)
    if base.with_duration(sc.duration) != sc:
        raise ValueError(f"scenario {sc.name!r} differs from its file {spec!r} over "
                         f"{sc.duration:g} s: write it to TOML to run it")
    return [spec] if base.duration == sc.duration else [spec, "--duration", repr(sc.duration)]


# ---------------------------------------------------------------------------------------------
# the router


@dataclass(frozen=True)
class RouterConfig:
    """A ``pac router``: zenoh's router mode on its ``network``'s endpoints (:attr:`bus`); with
    ``network.secure`` in the security profile, whose access control names the vehicle's
    keys."""

    network: Network = field(default_factory=Network)

    @property
    def bus(self) -> BusConfig:
        """The router's session: it listens on the default endpoint unless given --listen."""
        n = self.network
        return BusConfig(mode="router", listen=n.listen or (DEFAULT_ENDPOINT,),
                         connect=n.connect, base_file=n.zenoh_config, gossip_scouting=n.gossip)

    def session(self) -> BusConfig:
        n = self.network
        if n.secure is None:
            return self.bus
        return security.secure(self.bus, n.secure, n.identity or security.ROUTER, n.vehicle)


def router_config(args: argparse.Namespace) -> RouterConfig:
    """``pac router``'s options (:func:`add_bus_arguments`)."""
    return RouterConfig(network(args))


def router_argv(cfg: RouterConfig) -> list[str]:
    """``router [--vehicle V] ...``: what :func:`router_config` parses back into ``cfg`` (the
    vehicle matters to the security profile only, and is given with it). ValueError for
    options a router does not take (``fusion_ids``) or a level it would not log at."""
    n = cfg.network
    if (n.fusion_ids, n.log_level) != (None, Network.log_level):
        raise ValueError(f"fusion_ids = {n.fusion_ids!r}, log_level = {n.log_level!r}: a "
                         f"router's command line gives neither")
    given = n.secure is not None or n.vehicle != wire.DEFAULT_VEHICLE
    vehicle = [_flag_of(Network, "vehicle"), n.vehicle] if given else []
    return ["router", *vehicle, *fields_argv(n, _SESSION_ARGV)]


# ---------------------------------------------------------------------------------------------
# logging and signals


class _StderrNow(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record: a rich progress bar or
    live view redirects it, and the lines then appear above the bar instead of through it."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def setup_logging(level: str, name: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO), handlers=[_StderrNow()],
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
    )
    return logging.getLogger(name)


def plant_token_key(vehicle: str) -> str:
    """The plant's liveliness token, ``pac/<vehicle>/alive/plant/plant``."""
    return wire.alive_key(vehicle, wire.ROLE_PLANT, "plant")


def run_ended(plant_up: bool, last_tick: int | None, steps: int) -> bool:
    """True when the run is over for a worker or a replica (docs/protocol.md §7, "The end of a
    run"): the plant's token has gone while the newest tick its clock took is the scenario's
    last, ``steps`` − 1. A plant that dies before it is restarted by its supervisor, and one
    that runs on (``pac plant --forever``) ticks past it at once, so neither ends anyone."""
    return not plant_up and last_tick == steps - 1


#: How long a worker's re-opened session may see no plant before the worker takes the run as
#: over [s]: far above a plant's restart by its supervisor (0.1-2 s) and the new session's
#: links (within 2 s).
RUN_GONE_S: Final = 10.0


def run_gone(reopened: bool, plant_seen: bool, waited_s: float) -> bool:
    """True when a worker whose session re-opened (:mod:`pac.workers.hearing`) has seen no
    plant in it for :data:`RUN_GONE_S` (docs/protocol.md §7, "The end of a run"): the plant
    ended the run while the worker was re-opening, so the worker never saw the last tick, and
    no plant will come. A first session waits for its plant as long as it takes."""
    return reopened and not plant_seen and waited_s > RUN_GONE_S


def freeze_heap() -> None:
    """Collect, then move every object the process holds out of the garbage collector's
    reach (``gc.freeze``). A service calls it once its start-up is done (imports, scenario,
    offline sequences, session, subscriptions) and before it serves ticks, so that a full
    collection in the loop scans what the loop made since, not the whole start-up heap: in a
    fusion replica of a 64-hypothesis bank such a collection (about 10 ms of CPU) holds the
    GIL, so zenoh's callbacks queue nothing, for 35-290 ms of a 10 Hz run on a shared 2-core
    machine, while fusion's real-time deadline is 50 ms (docs/benchmarks.md, "10 Hz with 64
    and 128 workers"); the replicas, running the same code on the same reports, collect at
    nearly the same tick. The start-up objects live as long as the process anyway."""
    gc.collect()
    gc.freeze()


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
