"""Launch manifests: which pac processes run on which machine, and how they find each other
(docs/architecture.md §7 "Across machines"). ``pac launch MANIFEST --host NAME`` runs one host's
share.

Format (TOML; every key not listed here is refused)::

    [scenario]
    name = "sim2"          # built-in name, or a TOML path (relative to the manifest's folder)
    run = "netns"          # run id shared by every process (required: the same on every host)
    seed = 0               # plant noise seed (default 0)
    vehicle = "auv0"       # key prefix pac/<vehicle> (default auv0)
    mode = "realtime"      # "realtime" (default): the plant runs the scenario at `speed` x real
                           #   time, then keeps the vehicle on its last heading command until
                           #   stopped (plant --forever); "lockstep": as fast as the loop goes,
                           #   and the plant exits 0 (not restarted) at the end of the scenario
    speed = 1.0            # realtime only (default 1)
    deadline = 0.05        # fusion's per-tick deadline in seconds; realtime: below the tick
                           #   period dt / speed (default: the fusion service's, half of it;
                           #   in lockstep the service's too)
    duration = 90.0        # override the scenario's length (default: the scenario's)
    startup_timeout = 60.0 # how long the plant waits for every worker and replica to answer
                           #   before tick 0 (default: the plant's, 30 s)
    out = "runs/netns"     # lockstep only: the plant writes the run's runs.npz and
                           #   summary.json there at the end (relative to the manifest's
                           #   folder; docs/outputs.md), as `pac plant --out` does

    [hosts.plant]
    address = "10.231.0.1"             # how the other hosts reach this one
    listen = "tcp/10.231.0.1:7447"     # the host's endpoint (default tcp/<address>:7447)
    plant = true                       # roles: plant, fusion ids, worker (hypothesis) ids, router
    fusion = ["a"]
    workers = []
    router = false                     # true: this host's endpoint is the hub (at most one
                                       #   host; default: the plant's host)
    ports = [7448, 7449]               # where the host's plant, then its fusion replicas,
                                       #   listen (default: listen port + 1, + 2, ...)
    spares = 1                         # spare workers kept ready (default: 1 on a host with
                                       #   workers; none, and refused, with [security] but
                                       #   for a moving bank, whose certificates name slots)
    hypotheses_per_worker = 8          # the host's workers, this many to a process (default:
                                       #   1 up to 16 of them, else about 4 processes per core
                                       #   of the host that launches; 1, and more refused,
                                       #   with [security] or a moving bank)

    external = ["j2"]                  # optional, top level: hypotheses left to outside
                                       #   workers (docs/worker.md), placed on no host; the
                                       #   plant waits for them as for the others

    [security]                         # optional: the security profile (pac/bus/security.py):
    dir = "certs"                      #   `pac certs` output, relative to the manifest's folder;
                                       #   every process gets --secure DIR (and refuses
                                       #   to start unless every endpoint is tls/HOST:PORT)

Validation, up front, names the offending entry: unknown keys; exactly one plant; at least one
fusion replica, none placed twice; host, fusion, worker and vehicle ids by the one id rule
(:func:`pac.core.checks.identifier`); every hypothesis of the scenario placed exactly once or
``external`` (not both), nothing else placed or external, no external one in a moving bank;
endpoints ``tcp|tls|udp/HOST:PORT`` with 1 <= PORT <= 65535 and HOST the
host's address (or a wildcard); no two hosts on the same endpoint; no empty host; in realtime
mode a ``deadline`` below the tick period dt / speed.

Links and endpoints
-------------------
The links are explicit and linear in the bank, as under ``pac run`` (docs/architecture.md §7,
"Topology"); no process learns another by gossip:

* the plant and each fusion replica listen on an endpoint of their own on their host: the
  host's ``ports`` in order (plant first, then its replicas; default: the ``listen`` port + 1,
  + 2, ...), at the protocol and address of ``listen``;
* the *hub* — a ``pac router`` on the ``listen`` endpoint of the host with ``router = true``,
  or of the plant's host when no host says so — is where observers (``pac monitor``, a test)
  and outside workers attach as clients; it routes every key of the loop to them and carries
  no tick;
* the plant dials the hub; each replica dials the hub, the plant and the replicas before it
  (manifest order); every worker and spare dials the plant, every replica and the hub, and
  listens nowhere.

Every link is retried forever by its dialler, so a partitioned host comes back once the
network heals, and every hot-path message (measurement, report, control) takes one hop.
"""

from __future__ import annotations

import ipaddress
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import tomllib

from pac import runtime, wire
from pac.bus import BusConfig
from pac.core import checks
from pac.core import scenario as scenario_mod
from pac.core.scenario import Scenario
from pac.deploy.supervisor import ProcessSpec
from pac.fusion import command as fusion_command
from pac.fusion.service import FusionConfig, deadline_error
from pac.plant import command as plant_command
from pac.plant.service import PlantConfig
from pac.runtime import LoopRef, RouterConfig
from pac.workers import command as worker_command
from pac.workers.service import WorkerConfig, process_name, spare_line

PROTOCOLS: Final = ("tcp", "tls", "udp")
MODES: Final = ("realtime", "lockstep")
DEFAULT_PORT: Final = 7447

#: How a launched process runs ``pac``: this interpreter, no console script needed on PATH.
PAC_COMMAND: Final = (sys.executable, "-m", "pac.cli")

_TOP_KEYS: Final = frozenset({"scenario", "hosts", "security", "external"})
_SCENARIO_KEYS: Final = frozenset({"name", "run", "seed", "vehicle", "mode", "speed",
                                   "deadline", "duration", "out", "startup_timeout"})
_HOST_KEYS: Final = frozenset({"address", "listen", "plant", "fusion", "workers", "router",
                               "spares", "ports", "hypotheses_per_worker"})
_SECURITY_KEYS: Final = frozenset({"dir"})

_RUN_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}")
_RUN_RULE: Final = "must be 1-128 letters, digits, _ . : or -, starting with a letter or digit"
_HOSTNAME_RE: Final = re.compile(
    r"(?=.{1,253}\Z)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
    r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")
_ENDPOINT_RE: Final = re.compile(r"(?P<proto>[a-z0-9]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[^:/\[\]]+)"
                                 r":(?P<port>[0-9]+)")
_WILDCARDS: Final = frozenset({"0.0.0.0", "::"})


class ManifestError(ValueError):
    """A launch manifest is malformed; the message names the offending entry."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Endpoint:
    """A zenoh endpoint ``protocol/host:port`` (IPv6 hosts without brackets here)."""

    protocol: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.protocol}/{host}:{self.port}"

    def with_host(self, host: str) -> Endpoint:
        return Endpoint(self.protocol, host, self.port)

    @classmethod
    def parse(cls, text: object, where: str) -> Endpoint:
        """Parse ``tcp/HOST:PORT`` (also ``tls``, ``udp``); ManifestError naming ``where``."""
        with checks.reported_as(ManifestError):
            if not isinstance(text, str) or (m := _ENDPOINT_RE.fullmatch(text)) is None:
                raise checks.invalid(where, text,
                                     "must be PROTOCOL/HOST:PORT, e.g. 'tcp/10.231.0.1:7447'")
            proto, host, port = m["proto"], m["host"], int(m["port"])
            if proto not in PROTOCOLS:
                raise checks.invalid(where, text, f"protocol {proto!r} is not one of "
                                     f"{', '.join(PROTOCOLS)}")
            if not 1 <= port <= 65535:
                raise checks.invalid(where, text, f"port {port} is not in 1-65535")
            host = host[1:-1] if host.startswith("[") else host
            _check_address(host, where, text)
        return cls(proto, host, port)


@dataclass(frozen=True)
class ScenarioSection:
    """The ``[scenario]`` table: what the loop runs, shared by every host."""

    name: str                       # built-in scenario name, or an absolute TOML path
    run_id: str                     # the TOML key `run`
    seed: int = 0
    vehicle: str = wire.DEFAULT_VEHICLE
    mode: str = "realtime"
    speed: float = runtime.DEFAULT_SPEED
    deadline: float | None = None   # fusion's (None: the fusion service's default)
    duration: float | None = None
    out: Path | None = None         # the plant's run directory (lockstep only)
    startup_timeout: float = PlantConfig.wait_timeout  # the plant's readiness wait [s]


@dataclass(frozen=True)
class HostSpec:
    """One ``[hosts.<name>]`` table: a machine, its endpoint and its roles."""

    name: str
    address: str
    listen: Endpoint
    plant: bool = False
    fusion: tuple[str, ...] = ()
    workers: tuple[str, ...] = ()
    router: bool = False
    spares: int | None = None  # None: the default (1 with workers, 0 in the security profile
    #   but for a moving bank)
    ports: tuple[int, ...] = ()  # the plant's, then each replica's (:attr:`listening_roles`)
    #: hypotheses per worker process; None: the default (resolved by :func:`from_dict`)
    hypotheses_per_worker: int | None = None

    @property
    def endpoint(self) -> Endpoint:
        """Where the other hosts connect: the listen protocol and port at ``address``."""
        return self.listen.with_host(self.address)

    @property
    def listening_roles(self) -> list[str]:
        """The processes that listen on :attr:`ports`, in order: plant, then its replicas."""
        return (["plant"] if self.plant else []) + [f"fusion-{f}" for f in self.fusion]

    def role_listen(self, role: str) -> Endpoint:
        """Where ``role`` (of :attr:`listening_roles`) listens: its port at ``listen``."""
        return Endpoint(self.listen.protocol, self.listen.host,
                        self.ports[self.listening_roles.index(role)])

    def role_endpoint(self, role: str) -> Endpoint:
        """Where the others dial ``role``: its port at ``address``."""
        return self.role_listen(role).with_host(self.address)

    @property
    def worker_groups(self) -> dict[str, tuple[str, ...]]:
        """Each worker process's name and the hypotheses it hosts, in order."""
        groups = worker_command.groups(self.workers, self.hypotheses_per_worker or 1)
        return {process_name(g): g for g in groups}

    @property
    def process_names(self) -> list[str]:
        """Its processes in start order (the hub's router first)."""
        return ((["router"] if self.router else []) + (["plant"] if self.plant else [])
                + [f"fusion-{f}" for f in self.fusion] + list(self.worker_groups)
                + [f"spare-{i + 1}" for i in range(self.spares or 0)])


@dataclass(frozen=True)
class SecuritySection:
    """The optional ``[security]`` table (TLS material for the secure profile)."""

    dir: Path


@dataclass(frozen=True)
class Manifest:
    """A validated launch manifest. Build it with :func:`load` or :func:`from_dict`."""

    scenario: ScenarioSection
    hosts: tuple[HostSpec, ...]
    loop_scenario: Scenario  # the scenario as every process loads it (with its duration)
    security: SecuritySection | None = None
    source: str = ""
    external: tuple[str, ...] = ()  # hypotheses left to outside workers (docs/worker.md)

    def host(self, name: str) -> HostSpec:
        """The host called ``name``; ManifestError naming the known hosts otherwise."""
        for h in self.hosts:
            if h.name == name:
                return h
        raise ManifestError(f"unknown host {name!r}: {self.source or 'the manifest'} has "
                            f"{', '.join(h.name for h in self.hosts)}")

    @property
    def host_names(self) -> list[str]:
        return [h.name for h in self.hosts]

    @property
    def hypothesis_ids(self) -> tuple[str, ...]:
        return tuple(self.loop_scenario.hypothesis_ids)

    @property
    def fusion_ids(self) -> list[str]:
        return [f for h in self.hosts for f in h.fusion]

    @property
    def hub(self) -> HostSpec:
        """The host whose ``listen`` endpoint is the hub (its ``router = true``)."""
        return next(h for h in self.hosts if h.router)

    @property
    def plant_endpoint(self) -> Endpoint:
        """Where every process dials the plant."""
        h = next(h for h in self.hosts if h.plant)
        return h.role_endpoint("plant")

    @property
    def fusion_endpoints(self) -> tuple[Endpoint, ...]:
        """Where every process dials each replica, in :attr:`fusion_ids` order."""
        return tuple(h.role_endpoint(f"fusion-{f}") for h in self.hosts for f in h.fusion)

    def bus_for(self, host: str, name: str) -> BusConfig:
        """The session of process ``name`` on ``host`` (the module docstring's links)."""
        h = self.host(host)
        hub = str(self.hub.endpoint)
        fusions = tuple(str(e) for e in self.fusion_endpoints)
        if name == "router":
            return BusConfig(mode="router", listen=(str(h.listen),), gossip_scouting=False)
        if name == "plant":
            return BusConfig(listen=(str(h.role_listen(name)),), connect=(hub,),
                             gossip_scouting=False)
        if name.startswith("fusion-"):
            before = fusions[:self.fusion_ids.index(name.removeprefix("fusion-"))]
            return BusConfig(listen=(str(h.role_listen(name)),),
                             connect=(hub, str(self.plant_endpoint), *before),
                             gossip_scouting=False)
        return BusConfig(connect=(str(self.plant_endpoint), *fusions, hub),
                         gossip_scouting=False)

    def processes_for(self, host: str, *,
                      pac: Sequence[str] = PAC_COMMAND) -> list[ProcessSpec]:
        """The supervised processes of ``host``: ``pac router|plant|fusion|worker ...`` command
        lines (``pac`` is how to run the CLI), on the links of the module docstring."""
        h = self.host(host)
        hosted = h.worker_groups
        specs = []
        for name in h.process_names:
            spare = name.startswith("spare-")
            group = "worker" if spare or name in hosted else None
            ident = None
            if name in hosted:
                wid, *more = hosted[name]
                ident = spare_line(wid, slot=self._slot(wid), more=tuple(more))
            specs.append(ProcessSpec(name, (*pac, *self._argv(name, self.bus_for(host, name),
                                                              hosted.get(name, ()))),
                                     restart=True, env={"PYTHONUNBUFFERED": "1"}, group=group,
                                     spare=spare, ident=ident))
        return specs

    @property
    def slot_keys(self) -> bool:
        """Whether the workers' keys and certificates name slots (docs/protocol.md §6.9): a
        moving bank with ``[security]``."""
        return self.security is not None and self.loop_scenario.bank.moving

    def _slot(self, wid: str) -> int | None:
        """The slot a worker of the scenario's bank holds where keys name slots, else None."""
        return self.hypothesis_ids.index(wid) if self.slot_keys else None

    def newcomer_spec(self, host: str, added: wire.BankSlot, join_tick: int, index: int, *,
                      pac: Sequence[str] = PAC_COMMAND) -> ProcessSpec:
        """A moving bank's newcomer on ``host`` (:mod:`pac.deploy.bank`): a worker of θ =
        ``added.theta`` under ``added.id`` joining at ``join_tick`` in slot ``index`` (with
        ``[security]``: that slot's certificate), on a worker's links; a ready spare takes it
        on (its stdin line)."""
        bus = self.bus_for(host, f"worker-{added.id}")
        theta = dict(added.theta)
        secure = None if self.security is None else self.security.dir
        loop = LoopRef(scenario=self.loop_scenario, run_id=self.scenario.run_id,
                       vehicle=self.scenario.vehicle, bus=bus, fusion_ids=tuple(self.fusion_ids),
                       secure=secure)
        slot = index if self.slot_keys else None
        argv = worker_command.argv(WorkerConfig(loop=loop, wid=added.id, theta=theta,
                                                join_tick=join_tick, slot=slot))
        return ProcessSpec(f"worker-{added.id}", (*pac, *argv), restart=True,
                           env={"PYTHONUNBUFFERED": "1"}, group="worker",
                           ident=spare_line(added.id, theta, join_tick, slot))

    def _argv(self, name: str, bus: BusConfig, wids: tuple[str, ...] = ()) -> list[str]:
        """The command line of the process ``name`` on the session ``bus`` (a worker process:
        hosting ``wids``)."""
        sc = self.scenario
        secure = None if self.security is None else self.security.dir
        pace = None if sc.mode == "lockstep" else sc.speed
        if name == "router":
            return runtime.router_argv(RouterConfig(bus=replace(bus, mode="router"),
                                                    vehicle=sc.vehicle, secure=secure))
        loop = LoopRef(scenario=self.loop_scenario, run_id=sc.run_id, vehicle=sc.vehicle,
                       bus=bus, fusion_ids=tuple(self.fusion_ids), secure=secure)
        if name == "plant":
            out = [] if sc.out is None else ["--out", str(sc.out)]
            return plant_command.argv(PlantConfig(
                loop=loop, seed=sc.seed, speed=pace, forever=pace is not None,
                wait_workers=len(self.hypothesis_ids), wait_fusion=len(self.fusion_ids),
                wait_timeout=sc.startup_timeout)) + out
        if name.startswith("fusion-"):
            return fusion_command.argv(FusionConfig(
                loop=loop, fid=name.removeprefix("fusion-"), deadline=sc.deadline, speed=pace))
        wid = wids[0] if wids else None  # None: a spare
        slot = None if wid is None else self._slot(wid)
        return worker_command.argv(WorkerConfig(loop=loop, wid=wid, slot=slot,
                                                more=tuple(wids[1:])))


# --------------------------------------------------------------------------- loading


def load(path: str | Path) -> Manifest:
    """Read and validate a manifest file; scenario and security paths are taken relative to
    the manifest's folder. ManifestError (prefixed with the file name) on any problem."""
    p = Path(path)
    if not p.is_file():
        raise ManifestError(f"manifest file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{p}: not valid TOML: {exc}") from None
    try:
        return from_dict(data, base_dir=p.parent, source=str(p))
    except ManifestError as exc:
        raise ManifestError(f"{p}: {exc}") from None


def from_dict(data: Mapping[str, Any], *, base_dir: str | Path = ".",
              source: str = "") -> Manifest:
    """Validate a parsed manifest (see the module docstring for the format)."""
    with checks.reported_as(ManifestError):
        return _from_dict(data, Path(base_dir), source)


def _from_dict(data: Mapping[str, Any], base: Path, source: str) -> Manifest:
    checks.table(data, "", _TOP_KEYS)
    if "scenario" not in data:
        raise ManifestError("missing table [scenario]")
    section = _scenario_section(data["scenario"], base)
    try:
        sc = scenario_mod.load(section.name)
    except scenario_mod.ScenarioError as exc:
        raise checks.invalid("scenario.name", section.name, str(exc)) from None
    if section.duration is not None:
        sc = sc.with_duration(section.duration)
    hyp_ids = sc.hypothesis_ids
    why = deadline_error(
        section.deadline, sc.dt, None if section.mode == "lockstep" else section.speed)
    if why is not None:
        raise checks.invalid("scenario.deadline", section.deadline, why)

    hosts_table = data.get("hosts")
    if not isinstance(hosts_table, dict) or not hosts_table:
        raise ManifestError("missing or empty table [hosts]: give at least one [hosts.<name>]")
    hosts = tuple(_host(name, table) for name, table in hosts_table.items())

    seen_ep: dict[tuple[str, str, int], str] = {}
    for h in hosts:
        key = (h.endpoint.protocol, h.endpoint.host, h.endpoint.port)
        if key in seen_ep:
            raise ManifestError(f"hosts.{h.name}.listen: endpoint {h.endpoint} is already "
                                f"hosts.{seen_ep[key]}'s")
        seen_ep[key] = h.name

    plants = [h.name for h in hosts if h.plant]
    if not plants:
        raise ManifestError("no plant: set plant = true on exactly one [hosts.<name>]")
    if len(plants) > 1:
        raise ManifestError(f"two plants: hosts.{plants[0]}.plant and hosts.{plants[1]}.plant "
                            f"are both true; exactly one host runs the plant")
    routers = [h.name for h in hosts if h.router]
    if len(routers) > 1:
        raise ManifestError(f"two hubs: hosts.{routers[0]}.router and hosts.{routers[1]}.router "
                            f"are both true; at most one host holds the hub")
    if not routers:  # the hub defaults to the plant's host
        hosts = tuple(replace(h, router=h.plant) for h in hosts)
    owner = {key: f"hosts.{name}.listen" for key, name in seen_ep.items()}
    for h in hosts:  # every plant and replica port: on no host's endpoint, nor on another's
        for role in h.listening_roles:
            ep = h.role_endpoint(role)
            key = (ep.protocol, ep.host, ep.port)
            if key in owner:
                raise ManifestError(f"hosts.{h.name}.ports: {role} on {ep} collides with "
                                    f"{owner[key]}")
            owner[key] = f"hosts.{h.name}'s {role}"

    fusion_at: dict[str, str] = {}
    for h in hosts:
        for fid in h.fusion:
            if fid in fusion_at:
                raise ManifestError(f"hosts.{h.name}.fusion: fusion id {fid!r} is placed "
                                    f"twice (also in hosts.{fusion_at[fid]}.fusion)")
            fusion_at[fid] = h.name
    if not fusion_at:
        raise ManifestError("no fusion replica: give fusion = [\"a\"] on some host")

    def place(wid: str, field: str) -> None:
        """One hypothesis placed at ``field`` (a host's workers, or external): once only."""
        if wid not in hyp_ids:
            raise ManifestError(f"{field}: {wid!r} is not a hypothesis of scenario {sc.name} "
                                f"({', '.join(hyp_ids)})")
        if wid in worker_at:
            raise ManifestError(f"{field}: hypothesis {wid!r} is placed twice (also in "
                                f"{worker_at[wid]})")
        worker_at[wid] = field

    worker_at: dict[str, str] = {}  # wid -> the field that places it
    for h in hosts:
        for wid in h.workers:
            place(wid, f"hosts.{h.name}.workers")
    external = _ids(data.get("external", []), "external")
    for wid in external:
        place(wid, "external")
        if sc.bank.moving:
            raise ManifestError(f"external: {wid!r} with scenario {sc.name}, whose bank moves: "
                                f"a move may retire an outside worker, which no host can stop")
    missing = [w for w in hyp_ids if w not in worker_at]
    if missing:
        raise ManifestError(f"hypothesis {missing[0]!r} of scenario {sc.name} is placed on no "
                            f"host (unplaced: {', '.join(missing)}); add it to some "
                            f"hosts.<name>.workers, or to external")

    security = None
    if "security" in data:
        table = checks.table(data["security"], "security", _SECURITY_KEYS)
        d = checks.string(checks.required(table, "dir", "security"), "security.dir")
        security = SecuritySection(dir=(base / d).resolve())
    # a moving bank's certificates name slots: its spares open their session once told theirs
    fixed_identity = security is not None and not sc.bank.moving
    for h in hosts:
        if fixed_identity and h.spares:
            raise ManifestError(f"hosts.{h.name}.spares = {h.spares}: no spares with "
                                f"[security] (a worker's identity is its certificate, which a "
                                f"spare cannot take on later)")
        if h.spares and not h.workers:
            raise ManifestError(f"hosts.{h.name}.spares = {h.spares}: the host runs no worker")
        if (h.hypotheses_per_worker or 1) > 1 and (security is not None or sc.bank.moving):
            raise ManifestError(
                f"hosts.{h.name}.hypotheses_per_worker = {h.hypotheses_per_worker}: one "
                f"hypothesis per process " + ("with [security] (a worker's identity is its "
                                              "certificate, which names one hypothesis)"
                                              if security is not None else
                                              f"with scenario {sc.name}, whose bank moves (a "
                                              f"move retires one hypothesis's process)"))
    one_each = security is not None or sc.bank.moving
    hosts = tuple(replace(
        h, spares=(1 if h.workers and not fixed_identity else 0)
        if h.spares is None else h.spares,
        hypotheses_per_worker=h.hypotheses_per_worker or (
            1 if one_each else worker_command.default_per_process(len(h.workers),
                                                                  worker_command.cores())))
        for h in hosts)
    return Manifest(scenario=section, hosts=hosts, loop_scenario=sc, security=security,
                    source=source, external=external)


def _scenario_section(table: Any, base: Path) -> ScenarioSection:
    t = checks.table(table, "scenario", _SCENARIO_KEYS)
    name = checks.string(checks.required(t, "name", "scenario"), "scenario.name")
    if name.endswith(".toml") or "/" in name or "\\" in name:
        name = str((base / name).resolve())  # a path: relative to the manifest's folder
    run_id = checks.matches(checks.required(t, "run", "scenario"), "scenario.run", _RUN_RE,
                            _RUN_RULE)
    d = ScenarioSection  # the defaults of the keys left out
    mode = checks.choice(t.get("mode", d.mode), "scenario.mode", MODES)
    if mode == "lockstep" and "speed" in t:
        raise checks.invalid("scenario.speed", t["speed"], 'only for mode = "realtime"')
    out = None
    if "out" in t:
        if mode != "lockstep":
            raise checks.invalid("scenario.out", t["out"], 'only for mode = "lockstep": a '
                                 "realtime plant runs on past the scenario, so its run never "
                                 "ends")
        out = (base / checks.string(t["out"], "scenario.out")).resolve()
    return ScenarioSection(
        name=name, run_id=run_id, seed=checks.integer(t.get("seed", d.seed), "scenario.seed", ge=0),
        vehicle=checks.identifier(t.get("vehicle", d.vehicle), "scenario.vehicle"),
        mode=mode, speed=checks.positive(t.get("speed", d.speed), "scenario.speed"),
        deadline=checks.positive(t["deadline"], "scenario.deadline") if "deadline" in t else None,
        duration=checks.positive(t["duration"], "scenario.duration") if "duration" in t else None,
        out=out, startup_timeout=checks.positive(t.get("startup_timeout", d.startup_timeout),
                                                 "scenario.startup_timeout"))


def _host(name: str, table: Any) -> HostSpec:
    where = f"hosts.{name}"
    if not checks.is_identifier(name):
        raise ManifestError(f"[{where}]: host name {name!r}: {checks.ID_RULE}")
    t = checks.table(table, where, _HOST_KEYS)
    address = checks.string(checks.required(t, "address", where), f"{where}.address")
    _check_address(address, f"{where}.address", address)
    listen = Endpoint.parse(t.get("listen", f"tcp/{_bracket(address)}:{DEFAULT_PORT}"),
                            f"{where}.listen")
    if listen.host != address and listen.host not in _WILDCARDS:
        raise checks.invalid(f"{where}.listen", str(listen), f"its host must be the host's "
                             f"address {address!r} (or 0.0.0.0 / [::])")
    d = HostSpec  # the defaults of the keys left out
    plant = checks.boolean(t.get("plant", d.plant), f"{where}.plant")
    router = checks.boolean(t.get("router", d.router), f"{where}.router")
    fusion = _ids(t.get("fusion", list(d.fusion)), f"{where}.fusion")
    workers = _ids(t.get("workers", list(d.workers)), f"{where}.workers")
    if not (plant or router or fusion or workers):
        raise ManifestError(f"[{where}] runs no process: give it plant, fusion, workers or "
                            f"router")
    spares = t.get("spares")
    if spares is not None:
        spares = checks.integer(spares, f"{where}.spares", ge=0, le=8)
    per_worker = t.get("hypotheses_per_worker")
    if per_worker is not None:
        per_worker = checks.integer(per_worker, f"{where}.hypotheses_per_worker", ge=1)
    roles = int(plant) + len(fusion)
    ports: Any = t.get("ports", [listen.port + 1 + i for i in range(roles)])
    if not isinstance(ports, list) or len(ports) != roles:
        raise checks.invalid(f"{where}.ports", ports, f"must be a list of {roles} ports: the "
                             f"host's plant, then each of its fusion replicas")
    for i, port in enumerate(ports):
        checks.integer(port, f"{where}.ports[{i}]", ge=1, le=65535)
    return HostSpec(name=name, address=address, listen=listen, plant=plant, fusion=fusion,
                    workers=workers, router=router, spares=spares, ports=tuple(ports),
                    hypotheses_per_worker=per_worker)


def _ids(v: Any, path: str) -> tuple[str, ...]:
    """A list of distinct ids (the one id rule, :func:`pac.core.checks.identifier`)."""
    if not isinstance(v, list):
        raise checks.invalid(path, v, 'must be a list of ids like ["a"]')
    for i, x in enumerate(v):
        checks.identifier(x, f"{path}[{i}]")
    dupes = [x for i, x in enumerate(v) if x in v[:i]]
    if dupes:
        raise ManifestError(f"{path}: {dupes[0]!r} is placed twice")
    return tuple(v)


def _check_address(host: str, where: str, text: str) -> None:
    try:
        ipaddress.ip_address(host)
        return
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", host) or not _HOSTNAME_RE.fullmatch(host):
        raise checks.invalid(where, text, f"{host!r} is not an IP address or host name")


def _bracket(address: str) -> str:
    return f"[{address}]" if ":" in address else address
