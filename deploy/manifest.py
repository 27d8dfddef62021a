"""Launch manifests: which pac processes run on which machine, and how they find each other
(docs/architecture.md §7 "Across machines"). ``pac launch MANIFEST --host NAME`` runs one host's
share.

A manifest is a TOML file of the tables :class:`ManifestFile` types: ``[scenario]``
(:class:`ScenarioSection`), one ``[hosts.<name>]`` per machine (:class:`HostTable`), an
optional top-level ``external`` list and ``[security]`` (:class:`SecuritySection`). Each
field's type, range, default and meaning is written once, in its annotation; msgspec checks
them (:func:`pac.core.structs.convert`) and the field table of docs/deploy.md is made of them
(:func:`fields_markdown`). For example::

    [scenario]
    name = "sim2"
    run = "netns"

    [hosts.plant]
    address = "10.231.0.1"
    plant = true
    fusion = ["a"]

    [hosts.west]
    address = "10.231.0.2"
    workers = ["j1", "j2", "j3", "j4"]
    fusion = ["b"]

Validation, up front, names the offending entry: a field's own rule (its type, range, the one
id rule of :func:`pac.core.checks.identifier`, unknown keys), then the rules between fields,
one function each (:func:`from_dict`): exactly one plant; at most one hub; at least one fusion
replica, none placed twice; every hypothesis of the scenario placed exactly once or
``external`` (not both), nothing else placed or external, no external one in a moving bank;
endpoints ``tcp|tls|udp/HOST:PORT`` with HOST the host's address (or a wildcard); no two
hosts on the same endpoint, no plant or replica port on another's; no empty host; in realtime
mode a ``deadline`` below the tick period dt / speed; spares and several hypotheses per worker
process only where a worker's identity allows them.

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

import dataclasses
import ipaddress
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Final, Literal

import msgspec
import tomllib
from msgspec import Meta

from pac import runtime, wire
from pac.bus import BusConfig
from pac.core import checks, structs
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
#: Spare workers a host may keep ready.
MAX_SPARES: Final = 8

#: How a launched process runs ``pac``: this interpreter, no console script needed on PATH.
PAC_COMMAND: Final = (sys.executable, "-m", "pac.cli")

_RUN_RE: Final = r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}"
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
            return _endpoint(text, where)


def _endpoint(text: object, where: str) -> Endpoint:
    """:meth:`Endpoint.parse`; FieldError naming ``where``."""
    if not isinstance(text, str) or (m := _ENDPOINT_RE.fullmatch(text)) is None:
        raise checks.invalid(where, text, "must be PROTOCOL/HOST:PORT, e.g. 'tcp/10.231.0.1:7447'")
    proto, host, port = m["proto"], m["host"], int(m["port"])
    if proto not in PROTOCOLS:
        raise checks.invalid(where, text, f"protocol {proto!r} is not one of "
                             f"{', '.join(PROTOCOLS)}")
    if not 1 <= port <= 65535:
        raise checks.invalid(where, text, f"port {port} is not in 1-65535")
    host = host[1:-1] if host.startswith("[") else host
    _check_address(host, where, text)
    return Endpoint(proto, host, port)


def _doc(meaning: str, default: str = "") -> Meta:
    """A field's meaning (and, where it follows from other fields, its default in words)."""
    return Meta(description=meaning, extra={"default": default} if default else None)


def _rule(text: str) -> Meta:
    """The rule of a field where its type cannot say it (a check of the field's own)."""
    return Meta(extra={"rule": text})


Seconds = structs.Positive
Port = Annotated[int, Meta(ge=1, le=65535)]
Ids = Annotated[tuple[structs.Id, ...], _rule('must be a list of ids like ["a"]')]


class ScenarioSection(structs.Config, frozen=True):
    """The ``[scenario]`` table: what the loop runs, shared by every host."""

    name: Annotated[structs.Text, _doc(
        "built-in scenario name, or a TOML path (relative to the manifest's folder)")]
    run_id: Annotated[str, Meta(pattern=f"^{_RUN_RE}$"), _rule(_RUN_RULE), _doc(
        "run id shared by every process (the same on every host)")] = msgspec.field(name="run")
    seed: Annotated[int, Meta(ge=0), _doc("the plant's noise seed")] = 0
    vehicle: Annotated[structs.Id, _doc("key prefix pac/<vehicle>")] = wire.DEFAULT_VEHICLE
    mode: Annotated[Literal["realtime", "lockstep"], _doc(
        "realtime: the plant runs the scenario at speed × real time, then keeps the vehicle on "
        "its last heading command until stopped (plant --forever); lockstep: as fast as the "
        "loop goes, and the plant exits 0 (not restarted) at the end of the scenario")
    ] = "realtime"
    speed: Annotated[Seconds, _doc("realtime only: the pace, this many times dt")] = (
        runtime.DEFAULT_SPEED)
    deadline: Annotated[Seconds, _doc(
        "fusion's per-tick deadline [s]; realtime: below the tick period dt / speed",
        "the fusion service's: half a tick in realtime, 1 s in lockstep")] | None = None
    duration: Annotated[Seconds, _doc(
        "override the scenario's length [s]", "the scenario's")] | None = None
    out: Annotated[Path, _doc(
        "lockstep only: where the plant writes the run's runs.npz and summary.json at the end "
        "(relative to the manifest's folder), as pac plant --out does", "none")] | None = None
    startup_timeout: Annotated[Seconds, _doc(
        "how long the plant waits for every worker and replica to answer before tick 0 [s]")
    ] = PlantConfig.wait_timeout


class HostTable(structs.Config, frozen=True):
    """One ``[hosts.<name>]`` table as the file gives it: a machine, its endpoint, its roles."""

    address: Annotated[structs.Text, _rule("must be an IP address or a host name"), _doc(
        "how the other hosts reach this one")]
    listen: Annotated[str, _rule("must be PROTOCOL/HOST:PORT: tcp, tls or udp, HOST the "
                                 "address (or 0.0.0.0 / [::]), PORT in 1-65535"), _doc(
        "the host's endpoint: the hub's if the host holds it, and the protocol and address "
        "its plant and replicas listen at", f"tcp/<address>:{runtime.DEFAULT_PORT}")] | None = None
    plant: Annotated[bool, _doc("the host runs the plant (exactly one host)")] = False
    fusion: Annotated[Ids, _doc("the fusion replicas the host runs")] = ()
    workers: Annotated[Ids, _doc("the hypotheses whose workers the host runs")] = ()
    router: Annotated[bool, _doc(
        "this host's endpoint is the hub, a pac router (at most one host)",
        "false: the plant's host holds the hub")] = False
    spares: Annotated[int, Meta(ge=0, le=MAX_SPARES), _doc(
        "spare workers kept ready; none, and refused, with [security] but for a moving bank, "
        "whose certificates name slots", "1 on a host with workers")] | None = None
    ports: Annotated[tuple[Port, ...], _doc(
        "where the host's plant, then its fusion replicas, listen",
        "the listen port + 1, + 2, ...")] | None = None
    hypotheses_per_worker: Annotated[int, Meta(ge=1), _doc(
        "the host's workers, this many to a process; 1, and more refused, with [security] or "
        "a moving bank", "about 2 worker processes per core of the host that launches (1 up "
        "to 2 workers a core)")] | None = None

    def _check(self) -> None:
        _check_address(self.address, "address", self.address)
        listen = _endpoint(self.listen, "listen") if self.listen is not None else None
        if listen is not None and listen.host != self.address and listen.host not in _WILDCARDS:
            raise checks.invalid("listen", self.listen, f"its host must be the host's address "
                                 f"{self.address!r} (or 0.0.0.0 / [::])")
        _distinct(self.fusion, "fusion")
        _distinct(self.workers, "workers")
        roles = int(self.plant) + len(self.fusion)
        if self.ports is not None and len(self.ports) != roles:
            raise checks.invalid("ports", list(self.ports), f"must be a list of {roles} ports: "
                                 f"the host's plant, then each of its fusion replicas")


class SecuritySection(structs.Config, frozen=True):
    """The optional ``[security]`` table (TLS material for the secure profile)."""

    dir: Annotated[Path, _doc(
        "pac certs output, relative to the manifest's folder: every process gets --secure DIR "
        "(and refuses to start unless every endpoint is tls/HOST:PORT)")]


HostName = Annotated[str, Meta(pattern=f"^{checks.ID_PATTERN}$", title="host name",
                               extra={"rule": checks.ID_RULE})]


class ManifestFile(structs.Config, frozen=True):
    """A manifest file's tables, each field checked alone (:func:`from_dict` then checks the
    rules between them)."""

    scenario: ScenarioSection
    hosts: Annotated[dict[HostName, HostTable], Meta(min_length=1),
                     _rule("must be a table of at least one [hosts.<name>]")]
    external: Annotated[Ids, _doc(
        "hypotheses left to outside workers (docs/worker.md), placed on no host; the plant "
        "waits for them as for the others")] = ()
    security: SecuritySection | None = None

    def _check(self) -> None:
        _distinct(self.external, "external")


def _distinct(ids: Sequence[str], path: str) -> None:
    """No id twice in one list."""
    dupes = [x for i, x in enumerate(ids) if x in ids[:i]]
    if dupes:
        raise checks.FieldError(f"{path}: {dupes[0]!r} is placed twice", path)


@dataclass(frozen=True)
class HostSpec:
    """One host as it runs: its ``[hosts.<name>]`` table with every default resolved
    (:func:`from_dict`)."""

    name: str
    address: str
    listen: Endpoint
    plant: bool
    fusion: tuple[str, ...]
    workers: tuple[str, ...]
    router: bool
    spares: int
    ports: tuple[int, ...]  # the plant's, then each replica's (:attr:`listening_roles`)
    hypotheses_per_worker: int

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
        groups = worker_command.groups(self.workers, self.hypotheses_per_worker)
        return {process_name(g): g for g in groups}

    @property
    def process_names(self) -> list[str]:
        """Its processes in start order (the hub's router first)."""
        return ((["router"] if self.router else []) + (["plant"] if self.plant else [])
                + [f"fusion-{f}" for f in self.fusion] + list(self.worker_groups)
                + [f"spare-{i + 1}" for i in range(self.spares)])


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
            return runtime.router_argv(RouterConfig(runtime.Network.of(
                bus, vehicle=sc.vehicle, secure=secure)))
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
    """Validate a parsed manifest: each field alone (:class:`ManifestFile`), then the rules
    between fields, one function each; the defaults that follow from other fields resolved."""
    with checks.reported_as(ManifestError):
        file = structs.convert(data, ManifestFile)
        base = Path(base_dir)
        section = _scenario_section(file.scenario, data["scenario"], base)
        sc = _loop_scenario(section)
        security = None if file.security is None else SecuritySection(
            dir=(base / file.security.dir).resolve())
        hosts = tuple(_host(name, table, security is not None, sc)
                      for name, table in file.hosts.items())
        _check_endpoints_distinct(hosts)
        _check_one_plant(hosts)
        hosts = _with_hub(hosts)
        _check_ports_free(hosts)
        _check_fusion_placed_once(hosts)
        _check_hypotheses_placed_once(hosts, file.external, sc)
        _check_worker_processes(hosts, security is not None, sc)
    return Manifest(scenario=section, hosts=hosts, loop_scenario=sc, security=security,
                    source=source, external=file.external)


def _scenario_section(section: ScenarioSection, table: Mapping[str, Any], base: Path
                      ) -> ScenarioSection:
    """``[scenario]`` with its paths relative to the manifest's folder; ``speed`` only in
    realtime, ``out`` only in lockstep (``table``: the file's, which says what was given)."""
    if section.mode == "lockstep" and "speed" in table:
        raise checks.invalid("scenario.speed", table["speed"], 'only for mode = "realtime"')
    if section.out is not None and section.mode != "lockstep":
        raise checks.invalid("scenario.out", table["out"], 'only for mode = "lockstep": a '
                             "realtime plant runs on past the scenario, so its run never ends")
    name = section.name
    if name.endswith(".toml") or "/" in name or "\\" in name:
        name = str((base / name).resolve())  # a path: relative to the manifest's folder
    out = None if section.out is None else (base / section.out).resolve()
    return msgspec.structs.replace(section, name=name, out=out)


def _loop_scenario(section: ScenarioSection) -> Scenario:
    """The scenario every process loads (with the section's duration); a realtime deadline
    below its tick period."""
    try:
        sc = scenario_mod.load(section.name)
    except scenario_mod.ScenarioError as exc:
        raise checks.invalid("scenario.name", section.name, str(exc)) from None
    if section.duration is not None:
        sc = sc.with_duration(section.duration)
    why = deadline_error(section.deadline, sc.dt,
                         None if section.mode == "lockstep" else section.speed)
    if why is not None:
        raise checks.invalid("scenario.deadline", section.deadline, why)
    return sc


def _host(name: str, t: HostTable, secure: bool, sc: Scenario) -> HostSpec:
    """One host with its defaults resolved (listen endpoint, ports, spares, hypotheses per
    worker process: with ``[security]`` if ``secure``, for ``sc``'s bank); a host runs some
    process."""
    if not (t.plant or t.router or t.fusion or t.workers):
        raise ManifestError(f"[hosts.{name}] runs no process: give it plant, fusion, workers "
                            f"or router")
    listen = _endpoint(t.listen or f"tcp/{_bracket(t.address)}:{runtime.DEFAULT_PORT}",
                       f"hosts.{name}.listen")
    roles = int(t.plant) + len(t.fusion)
    ports = t.ports if t.ports is not None else tuple(listen.port + 1 + i for i in range(roles))
    spares = t.spares if t.spares is not None else (
        worker_command.DEFAULT_SPARES
        if t.workers and worker_command.spares_allowed(secure, sc.bank.moving) else 0)
    per_worker = worker_command.per_process(t.hypotheses_per_worker, len(t.workers),
                                            secure=secure, moving=sc.bank.moving)
    return HostSpec(name=name, address=t.address, listen=listen, plant=t.plant,
                    fusion=t.fusion, workers=t.workers, router=t.router, spares=spares,
                    ports=ports, hypotheses_per_worker=per_worker)


def _check_endpoints_distinct(hosts: Sequence[HostSpec]) -> None:
    """No two hosts on one endpoint."""
    seen: dict[Endpoint, str] = {}
    for h in hosts:
        if h.endpoint in seen:
            raise ManifestError(f"hosts.{h.name}.listen: endpoint {h.endpoint} is already "
                                f"hosts.{seen[h.endpoint]}'s")
        seen[h.endpoint] = h.name


def _check_one_plant(hosts: Sequence[HostSpec]) -> None:
    plants = [h.name for h in hosts if h.plant]
    if not plants:
        raise ManifestError("no plant: set plant = true on exactly one [hosts.<name>]")
    if len(plants) > 1:
        raise ManifestError(f"two plants: hosts.{plants[0]}.plant and hosts.{plants[1]}.plant "
                            f"are both true; exactly one host runs the plant")


def _with_hub(hosts: tuple[HostSpec, ...]) -> tuple[HostSpec, ...]:
    """At most one host says ``router = true``; none: the plant's host holds the hub."""
    routers = [h.name for h in hosts if h.router]
    if len(routers) > 1:
        raise ManifestError(f"two hubs: hosts.{routers[0]}.router and hosts.{routers[1]}.router "
                            f"are both true; at most one host holds the hub")
    return hosts if routers else tuple(dataclasses.replace(h, router=h.plant) for h in hosts)


def _check_ports_free(hosts: Sequence[HostSpec]) -> None:
    """Every plant and replica port on no host's endpoint, nor on another's."""
    owner = {h.endpoint: f"hosts.{h.name}.listen" for h in hosts}
    for h in hosts:
        for role in h.listening_roles:
            ep = h.role_endpoint(role)
            if ep in owner:
                raise ManifestError(f"hosts.{h.name}.ports: {role} on {ep} collides with "
                                    f"{owner[ep]}")
            owner[ep] = f"hosts.{h.name}'s {role}"


def _check_fusion_placed_once(hosts: Sequence[HostSpec]) -> None:
    """Each fusion id on one host; at least one replica."""
    fusion_at: dict[str, str] = {}
    for h in hosts:
        for fid in h.fusion:
            if fid in fusion_at:
                raise ManifestError(f"hosts.{h.name}.fusion: fusion id {fid!r} is placed "
                                    f"twice (also in hosts.{fusion_at[fid]}.fusion)")
            fusion_at[fid] = h.name
    if not fusion_at:
        raise ManifestError("no fusion replica: give fusion = [\"a\"] on some host")


def _check_hypotheses_placed_once(hosts: Sequence[HostSpec], external: Sequence[str],
                                  sc: Scenario) -> None:
    """Every hypothesis of the scenario on one host's workers or external, nothing else; no
    external one in a moving bank."""
    ids = sc.hypothesis_ids
    placed: dict[str, str] = {}  # wid -> the field that places it
    where = [(wid, f"hosts.{h.name}.workers") for h in hosts for wid in h.workers]
    for wid, field in [*where, *((wid, "external") for wid in external)]:
        if wid not in ids:
            raise ManifestError(f"{field}: {wid!r} is not a hypothesis of scenario {sc.name} "
                                f"({', '.join(ids)})")
        if wid in placed:
            raise ManifestError(f"{field}: hypothesis {wid!r} is placed twice (also in "
                                f"{placed[wid]})")
        placed[wid] = field
        if field == "external" and sc.bank.moving:
            raise ManifestError(f"external: {wid!r} with scenario {sc.name}, whose bank moves: "
                                f"a move may retire an outside worker, which no host can stop")
    missing = [w for w in ids if w not in placed]
    if missing:
        raise ManifestError(f"hypothesis {missing[0]!r} of scenario {sc.name} is placed on no "
                            f"host (unplaced: {', '.join(missing)}); add it to some "
                            f"hosts.<name>.workers, or to external")




def _check_worker_processes(hosts: Sequence[HostSpec], secure: bool, sc: Scenario) -> None:
    """Spares only on a host with workers and where a worker's identity allows one; one
    hypothesis per process with [security] or a moving bank."""
    for h in hosts:
        if not worker_command.spares_allowed(secure, sc.bank.moving) and h.spares > 0:
            raise ManifestError(f"hosts.{h.name}.spares = {h.spares}: no spares with "
                                f"[security] (a worker's identity is its certificate, which a "
                                f"spare cannot take on later)")
        if h.spares > 0 and not h.workers:
            raise ManifestError(f"hosts.{h.name}.spares = {h.spares}: the host runs no worker")
        if h.hypotheses_per_worker > 1 and (secure or sc.bank.moving):
            raise ManifestError(
                f"hosts.{h.name}.hypotheses_per_worker = {h.hypotheses_per_worker}: one "
                f"hypothesis per process " + ("with [security] (a worker's identity is its "
                                              "certificate, which names one hypothesis)"
                                              if secure else
                                              f"with scenario {sc.name}, whose bank moves (a "
                                              f"move retires one hypothesis's process)"))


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


# --------------------------------------------------------------------------- the docs' table


def fields_markdown() -> str:
    """The field table of docs/deploy.md, §1: every field of a manifest, from the structs'
    annotations (:func:`pac.core.structs.fields`)."""
    rows = ["| field | default | rule | meaning |", "|---|---|---|---|"]
    for prefix, cls in (("scenario.", ScenarioSection), ("hosts.<name>.", HostTable),
                        ("", ManifestFile), ("security.", SecuritySection)):
        for f in structs.fields(cls):
            if isinstance(f.default, Mapping) or f.key in ("scenario", "hosts", "security"):
                continue
            default = (f.default_text or ("required" if f.required else
                                          f"`{scenario_mod.toml_value(f.default)}`"))
            rows.append("| " + " | ".join(c.replace("|", "\\|") for c in (
                f"`{prefix}{f.key}`", default, f.rule, f.meaning)) + " |")
    return "\n".join(rows) + "\n"
