"""``pac run``: the whole loop as separate OS processes on one machine, supervised.

The run's own zenoh session is a zenoh router on the endpoint (the hub, where outside
observers and outside workers attach as clients) — or, with ``router``, a ``pac router``
process is and the run's session is a peer of the loop. The loop's links are explicit and
linear in the bank (docs/architecture.md §9): the plant and each fusion replica listen on a
port of their own (:attr:`RunConfig.ports`), every worker dials the plant, every replica and
the hub, nothing else, and no process learns others by gossip; the hot path never crosses the
hub, so the loop survives its loss. A supervisor restarts any process that
dies; scheduled faults (``Fault``) send real signals to real pids. When the plant has run the
scenario, every process is stopped and the plant's record becomes the §6 outputs with ``engine:
"distributed"`` (plus the ``alive`` mask and loop statistics).

A moving bank (docs/protocol.md §6.9): the run's session follows the replicas' ``Bank``
messages and controls, and :class:`pac.deploy.bank.BankFollower` acts on each move it
verifies on the replicas' posteriors: the newcomer to a ready spare (else a fresh ``pac
worker --theta``), a new spare started, the retired worker stopped for good.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from pac import files, runtime, wire
from pac.bus import BusConfig, BusError, ZenohBus, free_tcp_ports, security
from pac.core.scenario import Scenario
from pac.deploy.bank import BankFollower
from pac.deploy.supervisor import ProcessSpec, Supervisor
from pac.engine import outputs
from pac.engine.loops import (
    command_reference,
    desired_control,
    lq_cost,
    reference_bank,
)
from pac.engine.result import Simulation
from pac.engine.summary import summarize
from pac.fusion import command as fusion_command
from pac.fusion import service as fusion_service
from pac.fusion.service import FusionConfig, deadline_error
from pac.plant import command as plant_command
from pac.plant import service as plant_service
from pac.plant.service import EXIT_RECORD_FAILED, PlantConfig, read_record, stats_path
from pac.runtime import LoopRef, RouterConfig, option, positive_float, positive_int
from pac.wire.ticks import ProgressClock
from pac.workers import command as worker_command
from pac.workers.service import WorkerConfig, process_name, spare_line

log = logging.getLogger("pac.deploy.run")

_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9-]*/\S+:\d+")

_ACTIONS = {"kill": signal.SIGKILL, "kill-for-good": signal.SIGKILL, "stop": signal.SIGSTOP,
            "cont": signal.SIGCONT, "term": signal.SIGTERM}


class RunConfigError(ValueError):
    """A run refused before any process starts; the message names the field and its value."""


@dataclass(frozen=True)
class Fault:
    """A real signal sent to one process of the run at scenario time ``at_s``.

    ``kill`` is SIGKILL (the supervisor restarts the process), ``kill-for-good`` SIGKILL with
    no restart, ``stop``/``cont`` SIGSTOP/SIGCONT, ``term`` SIGTERM. Written on the command
    line as ``TARGET:ACTION@SECONDS``, e.g. ``worker-j1:kill@40``. :class:`RunConfig` refuses
    a target that is not one of the run's processes (:func:`process_names`) and a time
    outside the run."""

    target: str
    action: str
    at_s: float

    def __post_init__(self) -> None:
        if self.action not in _ACTIONS:
            raise ValueError(f"fault action {self.action!r}: one of {sorted(_ACTIONS)}")

    @property
    def text(self) -> str:
        """``TARGET:ACTION@SECONDS``, which :meth:`parse` reads back as this fault."""
        return f"{self.target}:{self.action}@{self.at_s!r}"

    @classmethod
    def parse(cls, text: str) -> Fault:
        try:
            target, rest = text.split(":", 1)
            action, at = rest.split("@", 1)
            return cls(target, action, float(at))
        except ValueError as exc:
            raise ValueError(f"fault {text!r}: expected TARGET:ACTION@SECONDS, e.g. "
                             f"worker-j1:kill@40 ({exc})") from None


def fault_argument(text: str) -> Fault:
    """``--fault TARGET:ACTION@SECONDS`` as argparse reads it: a bad one is a usage error."""
    try:
        return Fault.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """A ``pac run``; each field that ``pac run`` sets carries its option
    (:func:`pac.runtime.option`: flag, help, default, parsing written once, in ``pac run``'s
    help order), from which ``pac run`` and ``pac demo`` build their parsers and read the
    config back. Checked up front (:class:`RunConfigError`): every fault's target is a
    process of the run and its time a tick of the run; in real time fusion's deadline is below
    the tick period dt / speed (a fusion that may take a period or more per tick falls behind
    the plant after a burst). Lockstep has no period and no such check.

    Deadlines not given: the services' (:func:`pac.fusion.service.default_deadline`,
    :func:`pac.plant.service.default_deadline`): in lockstep 1 s and 2 s, in real time half a
    tick and 0.9 tick.
    """

    #: where the outputs go (docs/architecture.md §6) and the processes' logs (``logs/``)
    out: Path = option(help="output directory", metavar="DIR", kind="command")
    seed: int = option(0, "noise seed (default %(default)s)")
    scenario: Scenario = option(help="override the scenario's length", kind="scenario")
    endpoint: str = option(
        runtime.DEFAULT_ENDPOINT, "endpoint the run's mesh listens on (default %(default)s)",
        metavar="EP")
    #: real time, this many times dt; None: lockstep
    speed: float | None = option(
        runtime.DEFAULT_SPEED, "real time, X times faster than dt", kind="pace",
        lockstep_help="as fast as the loop goes, deterministic")
    fusion: int = option(2, "fusion replicas (hot standby; default %(default)s)", metavar="N",
                         parse=positive_int)
    fusion_deadline: float | None = option(
        None, f"fusion waits for reports this long (default "
              f"{fusion_service.LOCKSTEP_REPORTS_DEADLINE:g} s lockstep, the service's half a "
              f"tick real time; real time: below the tick)",
        metavar="SECONDS", parse=positive_float)
    plant_deadline: float | None = option(
        None, f"plant waits for u(k) this long (default "
              f"{plant_service.LOCKSTEP_CONTROL_DEADLINE:g} s lockstep, the service's "
              f"{plant_service.REALTIME_DEADLINE_TICKS:g} tick real time)",
        metavar="SECONDS", parse=positive_float)
    #: spare workers kept ready to take a dead worker's id (none with secure)
    spares: int = option(
        worker_command.DEFAULT_SPARES,
        "spare worker processes kept ready (imports done, session open); a killed worker's id "
        "goes to one at once and a new spare starts (default %(default)s; 0: restart the "
        "worker afresh; none with --secure)", metavar="N")
    faults: tuple[Fault, ...] = option(
        (), "inject a real fault (repeatable)", flag="--fault", metavar="TARGET:ACTION@S",
        parse=fault_argument, text=lambda f: f.text, repeat=True)
    secure: Path | None = option(
        None, f"security profile: mutual TLS and access control with the certificates of DIR "
              f"(`pac certs --out DIR`); the endpoint must be tls/HOST:PORT (default with "
              f"--secure {runtime.SECURE_DEFAULT_ENDPOINT})", metavar="DIR")
    #: hypotheses each worker process hosts (docs/architecture.md §7, "Several hypotheses per
    #: worker process"); None: :func:`pac.workers.command.default_per_process` of the bank
    #: and this machine's cores, and 1 in the security profile or with a moving bank
    hypotheses_per_worker: int | None = option(
        None, f"hypotheses each worker process hosts on its one session (default: as many as "
              f"keep about {worker_command.PROCESSES_PER_CORE} worker processes per core, 1 for "
              f"a bank that fits; 1 with --secure or a moving bank); a killed process takes its "
              f"K out of the posterior until it is back", metavar="K", parse=positive_int)
    #: hypotheses left to outside workers (docs/worker.md): not started, not supervised;
    #: the plant's readiness round trip waits for them as for the others
    external: tuple[str, ...] = option(
        (), "leave hypothesis WID to an outside worker (repeatable): the run starts "
            "everything else, prints the run id, endpoint and keys, and the plant waits for "
            "it (docs/worker.md)", metavar="WID", repeat=True)
    run_id: str = runtime.drawn(default_factory=lambda: uuid.uuid4().hex[:12])
    vehicle: str = wire.DEFAULT_VEHICLE
    startup_timeout: float = 60.0
    router: bool = False  # a `pac router` process listens on the endpoint instead of the hub
    #: the ports the plant and then each fusion replica listen on, on the endpoint's host
    #: (docs/architecture.md §9); free ports are picked when none are given
    ports: tuple[int, ...] = runtime.drawn(default=())

    def __post_init__(self) -> None:
        if not _ENDPOINT_RE.fullmatch(self.endpoint):
            raise RunConfigError(f"endpoint = {self.endpoint!r}: expected proto/host:port, e.g. "
                                 f"{runtime.DEFAULT_ENDPOINT}")
        if not self.ports:
            object.__setattr__(self, "ports", free_tcp_ports(
                1 + self.fusion, self.endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")))
        if len(self.ports) != 1 + self.fusion or len(set(self.ports)) != len(self.ports) \
                or not all(isinstance(p, int) and 1 <= p <= 65535 for p in self.ports):
            raise RunConfigError(f"ports = {list(self.ports)!r}: expected {1 + self.fusion} "
                                 f"distinct ports in 1..65535 (the plant's, then each fusion "
                                 f"replica's)")
        ids = self.scenario.hypothesis_ids
        for wid in self.external:
            if wid not in ids:
                raise RunConfigError(f"external = {wid!r}: not a hypothesis of scenario "
                                     f"{self.scenario.name!r} (ids: {', '.join(ids)})")
        if len(set(self.external)) != len(self.external):
            raise RunConfigError(f"external = {list(self.external)!r}: an id twice")
        if self.external and self.scenario.bank.moving:
            raise RunConfigError(
                f"external = {list(self.external)!r} with a moving bank: a move may retire an "
                f"outside worker, which pac run cannot stop; run it with every worker inside")
        if isinstance(self.spares, bool) or not isinstance(self.spares, int) or self.spares < 0:
            raise RunConfigError(f"spares = {self.spares!r}: expected an int >= 0")
        self._check_per_worker()
        why = deadline_error(self.fusion_deadline_s, self.scenario.dt, self.speed)
        if why is not None:
            raise RunConfigError(f"fusion_deadline = {self.fusion_deadline_s:g} s: {why}")
        names = process_names(self)
        last = (self.scenario.steps - 1) * self.scenario.dt
        for f in self.faults:
            text = f"{f.target}:{f.action}@{f.at_s:g}"
            if f.target not in names:
                raise RunConfigError(f"fault {text}: this run has no process {f.target!r} "
                                     f"(targets: {', '.join(names)})")
            if not 0.0 <= f.at_s <= last:
                raise RunConfigError(f"fault {text}: {f.at_s:g} s is outside the run (its "
                                     f"ticks are at 0 to {last:g} s)")

    def _check_per_worker(self) -> None:
        k = self.hypotheses_per_worker
        if k is None:
            return
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise RunConfigError(f"hypotheses_per_worker = {k!r}: expected an int >= 1")
        if k > 1 and self.secure is not None:
            raise RunConfigError(f"hypotheses_per_worker = {k} with secure: a worker's "
                                 f"identity is its certificate, which names one hypothesis")
        if k > 1 and self.scenario.bank.moving:
            raise RunConfigError(f"hypotheses_per_worker = {k} with a moving bank: a move "
                                 f"retires one hypothesis's process")

    @property
    def per_worker(self) -> int:
        """The hypotheses each worker process hosts (:attr:`hypotheses_per_worker`)."""
        return worker_command.per_process(self.hypotheses_per_worker,
                                          len(self.scenario.hypotheses),
                                          secure=self.secure is not None,
                                          moving=self.scenario.bank.moving)

    @property
    def lockstep(self) -> bool:
        """Publish z(k+1) as soon as u(k) is in, instead of pacing ticks in real time."""
        return self.speed is None

    @property
    def period(self) -> float | None:
        """The tick period dt / speed [s]; None in lockstep."""
        return None if self.speed is None else self.scenario.dt / self.speed

    @property
    def fusion_deadline_s(self) -> float:
        return self.fusion_config("a").tick_deadline

    @property
    def plant_deadline_s(self) -> float:
        return self.plant_config(None).control_deadline

    @property
    def fusion_ids(self) -> list[str]:
        return [chr(ord("a") + i) for i in range(self.fusion)]

    def _on_host(self, port: int) -> str:
        return f"{self.endpoint.rsplit(':', 1)[0]}:{port}"

    @property
    def plant_endpoint(self) -> str:
        """Where the plant listens (:attr:`ports`)."""
        return self._on_host(self.ports[0])

    @property
    def fusion_endpoints(self) -> tuple[str, ...]:
        """Where each fusion replica listens, in :attr:`fusion_ids` order (:attr:`ports`)."""
        return tuple(self._on_host(p) for p in self.ports[1:])

    def loop(self, bus: BusConfig | None = None) -> LoopRef:
        """What every child shares, on ``bus`` (default: a worker's, :meth:`worker_bus`)."""
        secure = None if self.secure is None else Path(self.secure).resolve()
        return LoopRef(scenario=self.scenario, run_id=self.run_id, vehicle=self.vehicle,
                       bus=self.worker_bus() if bus is None else bus,
                       fusion_ids=tuple(self.fusion_ids), secure=secure)

    def worker_bus(self) -> BusConfig:
        """A worker's (and a spare's) session: it dials the plant, every replica and the hub
        and listens nowhere, so the bank adds F + 2 links per worker and none between workers
        (docs/architecture.md §9)."""
        return BusConfig(connect=(self.plant_endpoint, *self.fusion_endpoints, self.endpoint),
                         gossip_scouting=False)

    def plant_bus(self) -> BusConfig:
        """The plant's session: listens on its port, dials the hub."""
        return BusConfig(listen=(self.plant_endpoint,), connect=(self.endpoint,),
                         gossip_scouting=False)

    def fusion_bus(self, fid: str) -> BusConfig:
        """Replica ``fid``'s session: listens on its port, dials the hub, the plant and the
        replicas before it (so every two replicas have one link)."""
        i = self.fusion_ids.index(fid)
        return BusConfig(listen=(self.fusion_endpoints[i],),
                         connect=(self.endpoint, self.plant_endpoint, *self.fusion_endpoints[:i]),
                         gossip_scouting=False)

    def plant_config(self, record: Path | None) -> PlantConfig:
        return PlantConfig(loop=self.loop(self.plant_bus()), seed=self.seed, speed=self.speed,
                           deadline=self.plant_deadline,
                           record=record, wait_workers=len(self.scenario.hypotheses),
                           wait_fusion=self.fusion, wait_timeout=self.startup_timeout)

    def fusion_config(self, fid: str) -> FusionConfig:
        return FusionConfig(loop=self.loop(self.fusion_bus(fid)), fid=fid,
                            deadline=self.fusion_deadline, speed=self.speed)


def process_names(cfg: RunConfig) -> list[str]:
    """The names of the run's processes, as :func:`process_specs` names them (fault targets):
    ``router`` (when used), ``plant``, ``worker-<wid>`` (``worker-<first>..<last>`` for a
    process of several hypotheses), ``fusion-<fid>``."""
    return ((["router"] if cfg.router else []) + ["plant"]
            + [process_name(g) for g in worker_groups(cfg)]
            + [f"fusion-{fid}" for fid in cfg.fusion_ids])


def internal_workers(cfg: RunConfig) -> list[str]:
    """The hypotheses whose workers the run starts: all but the external ones."""
    return [wid for wid in cfg.scenario.hypothesis_ids if wid not in cfg.external]


def worker_groups(cfg: RunConfig) -> list[tuple[str, ...]]:
    """The hypotheses of each worker process the run starts, in bank order."""
    return worker_command.groups(internal_workers(cfg), cfg.per_worker)


def spare_names(cfg: RunConfig) -> list[str]:
    """The spare workers' process names: ``spare-1``, ...; none in the security profile (a
    worker's identity is its certificate, which a spare cannot take on later) but for a moving
    bank, whose spare opens its session once told the slot whose certificate it takes."""
    if not worker_command.spares_allowed(cfg.secure is not None, cfg.scenario.bank.moving):
        return []
    return [f"spare-{i + 1}" for i in range(cfg.spares)]


def process_specs(cfg: RunConfig, record: Path) -> list[ProcessSpec]:
    """The run's processes, each ``pac <role> --id ...`` so that ``ps`` tells them apart."""
    pac = (sys.executable, "-m", "pac.cli")
    loop = cfg.loop()
    specs = [ProcessSpec("plant", (*pac, *plant_command.argv(cfg.plant_config(record))),
                         restart=False)]
    if cfg.router:
        router = RouterConfig(runtime.Network(vehicle=cfg.vehicle, listen=(cfg.endpoint,),
                                              gossip=False, secure=loop.secure))
        specs.insert(0, ProcessSpec("router", (*pac, *runtime.router_argv(router))))
    ids, out = cfg.scenario.hypothesis_ids, record.parent
    for wid, *more in worker_groups(cfg):
        slot = ids.index(wid) if loop.slot_keys else None  # its keys and certificate name it
        name = process_name((wid, *more))
        worker = WorkerConfig(loop, wid, slot=slot, stats=service_stats_path(out, name),
                              more=tuple(more))
        specs.append(ProcessSpec(name, (*pac, *worker_command.argv(worker)), group="worker",
                                 ident=spare_line(wid, slot=slot, more=tuple(more))))
    for name in spare_names(cfg):
        spare = WorkerConfig(loop, None, stats=service_stats_path(out, name))
        specs.append(ProcessSpec(name, (*pac, *worker_command.argv(spare)), group="worker",
                                 spare=True))
    for fid in cfg.fusion_ids:
        name = f"fusion-{fid}"
        fusion = replace(cfg.fusion_config(fid), stats=service_stats_path(out, name))
        specs.append(ProcessSpec(name, (*pac, *fusion_command.argv(fusion))))
    return specs


def service_stats_path(out: Path, name: str) -> Path:
    """Where the run's process ``name`` (a worker, spare or replica) writes its refusals at
    exit (``--stats``, :func:`pac.runtime.write_stats`): ``OUT/logs/<name>.stats.json``."""
    return out / "logs" / f"{name}.stats.json"


def service_refusals(out: Path, names: Sequence[str]) -> dict[str, dict[str, dict[str, int]]]:
    """The summary's ``services_rejected`` and ``refused_measurements`` (docs/outputs.md
    "loop"): per process of ``names`` that wrote its statistics, its refusals by reason; a
    process that wrote none (killed, never started) is left out."""
    rejected: dict[str, dict[str, int]] = {}
    measurements: dict[str, dict[str, int]] = {}
    for name in names:
        try:
            stats = json.loads(service_stats_path(out, name).read_text())
        except (OSError, ValueError):
            continue
        rejected[name] = dict(stats.get("rejected", {}))
        measurements[name] = dict(stats.get("refused_measurements", {}))
    return {"services_rejected": rejected, "refused_measurements": measurements}


def fault_time(tick: int, dt: float, stopped: tuple[float, float] | None, now: float,
               rate: float) -> float:
    """The scenario time [s] at which faults fall due: tick × dt while the plant ticks; while
    it is stopped (``stopped``: the due time and monotonic time of its SIGSTOP) its clock is
    still, so time goes on with the wall clock from the stop, ``rate`` scenario seconds a
    wall second (the speed in real time, 1 in lockstep): a ``plant:cont`` after a
    ``plant:stop`` is sent (docs/deploy.md §5). The stopped clock runs from the stop's own
    time ``stopped[0]`` (a lockstep plant may be a few ticks past it when the signal is sent,
    and ticks heard after the stop were published before the signal reached it), so
    ``plant:stop@2 plant:cont@3`` stops the plant for 1 s of wall time."""
    if stopped is None:
        return tick * dt
    s0, t0 = stopped
    return s0 + max(0.0, now - t0) * rate


def endpoint_error(endpoint: str, exc: BusError) -> str:
    """The one-line error of a run whose endpoint cannot be listened on."""
    cause = ("address already in use (another run or router listens there; choose another "
             "with --endpoint)" if "address already in use" in str(exc) else str(exc))
    return f"endpoint = {endpoint!r}: cannot listen: {cause}"


def hub_config(cfg: RunConfig) -> BusConfig:
    """The run's own session: a zenoh router on the endpoint (the hub), which routes every key
    of the loop to the clients attached there; with ``router``, a peer of the loop that dials
    the ``pac router``, the plant and the replicas. In the security profile the hub presents
    the ``router`` identity (it forwards others' messages), the peer the ``observer`` one (it
    only subscribes)."""
    if cfg.router:
        bus = BusConfig(connect=(cfg.endpoint, cfg.plant_endpoint, *cfg.fusion_endpoints),
                        gossip_scouting=False)
    else:
        bus = BusConfig(mode="router", listen=(cfg.endpoint,), gossip_scouting=False)
    if cfg.secure is None:
        return bus
    security.require(cfg.secure, security.mesh_identities(
        cfg.loop().worker_key_ids, cfg.fusion_ids, router=True))  # fail up front
    return security.secure(bus, cfg.secure, security.OBSERVER if cfg.router else security.ROUTER,
                           cfg.vehicle)


def write_model(cfg: RunConfig, path: Path) -> Path:
    """``model.npz``: the model block of ``runs.npz`` (:func:`pac.engine.outputs.model_arrays`:
    Phi, G, Qd, R, Hm, x0_hat, P0, floor, gains) with the bank's ``ids``, ``J`` and ``C`` (the
    paper's θ; NaN for another model), ``dt`` and what an outside worker needs of the model
    to run the same filter and controller as the run's whatever the model (docs/worker.md):
    the ``states`` and their ``state_units``, the ``reference_index`` of the state the
    command sets, the ``parameters`` with their ``parameter_units`` and each hypothesis's
    ``theta (H, P)`` in that order."""
    sc = cfg.scenario
    fam = sc.model
    arrays: dict[str, Any] = {
        **outputs.model_arrays(sc, reference_bank(sc)),
        "ids": np.array(sc.hypothesis_ids), "dt": np.array(sc.dt),
        "J": np.array([h.J for h in sc.hypotheses]), "C": np.array([h.C for h in sc.hypotheses]),
        "states": np.array(fam.states), "state_units": np.array(fam.state_units),
        "reference_index": np.array(fam.reference_index),
        "parameters": np.array(fam.parameters), "parameter_units": np.array(fam.parameter_units),
        "theta": np.array([h.theta for h in sc.hypotheses], dtype=float),
    }
    with files.replacing(path) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)
    return path


def run_info(cfg: RunConfig, model: Path) -> dict[str, Any]:
    """What the run's ``pac/<vehicle>/run`` queryable answers (docs/protocol.md §6.10)."""
    return {"v": wire.PROTOCOL_VERSION, "run": cfg.run_id, "vehicle": cfg.vehicle,
            "fusion_ids": list(cfg.fusion_ids), "external": list(cfg.external),
            "model": str(model.resolve())}


def external_instructions(cfg: RunConfig, model: Path) -> str:
    """What ``pac run --external`` prints: the run id, the endpoint, the model file and the
    exact keys an outside worker uses (docs/worker.md)."""
    v = cfg.vehicle
    lines = [f"run id {cfg.run_id}, endpoint {cfg.endpoint}, vehicle {v}, fusion replicas "
             f"{', '.join(cfg.fusion_ids)}",
             f"  session: a zenoh client of {cfg.endpoint}",
             f"  run info (query): {wire.run_info_key(v)}",
             f"  model: {model.resolve()}",
             f"  subscribe: {wire.measurement_key(v)}, {wire.probe_key(v)}"]
    for wid in cfg.external:
        lines += [f"  outside worker {wid}: token {wire.alive_key(v, wire.ROLE_WORKER, wid)}",
                  f"    ready {wire.ready_key(v, wire.ROLE_WORKER, wid)}",
                  f"    report {wire.worker_report_key(v, wid)}",
                  f"    hand-off (query) {wire.fusion_states_expr(v)}"]
    lines.append(f"the plant waits up to {cfg.startup_timeout:g} s for every worker's answer")
    return "\n".join(lines)


class DistributedRun:
    """Start, supervise, inject faults, collect. Use as a context manager::

        with DistributedRun(cfg) as run:
            run.wait()
        sim = run.result()
    """

    def __init__(self, cfg: RunConfig, on_tick: Callable[[int], None] | None = None) -> None:
        self.cfg = cfg
        self.on_tick = on_tick
        self.out = Path(cfg.out)
        self.record = self.out / "plant_record.msgpack"
        self.log_dir = self.out / "logs"
        self.supervisor: Supervisor | None = None
        self.bus: ZenohBus | None = None
        self.tick = -1
        self._clock = ProgressClock()
        self._tick_event = threading.Event()
        self.faults_done: list[dict[str, Any]] = []
        self.started = time.perf_counter()
        self.plant_exit: int | None = None
        self.bank: BankFollower | None = None  # a moving bank's: what pac run did per move
        self.plant_stopped: tuple[float, float] | None = None  # (at_s, monotonic) of a SIGSTOP
        self.model = self.out / "model.npz"  # the model block an outside worker reads

    def __enter__(self) -> DistributedRun:
        files.check_writable(self.out)  # before any process starts
        if self.record.exists():
            self.record.unlink()
        try:
            self.bus = ZenohBus(hub_config(self.cfg))
        except BusError as exc:
            raise RunConfigError(endpoint_error(self.cfg.endpoint, exc)) from None
        try:
            # the plant's progress key, not every measurement: the hub stays off the hot path
            self.bus.subscribe(wire.progress_key(self.cfg.vehicle), self._on_progress)
            write_model(self.cfg, self.model)
            if self.cfg.secure is None:  # the secure profile's observer may not answer queries
                info = msgpack.packb(run_info(self.cfg, self.model))
                self.bus.declare_queryable(wire.run_info_key(self.cfg.vehicle), lambda _s: info)
            if self.cfg.external:  # before any process starts: the outside worker's cue
                print(external_instructions(self.cfg, self.model), flush=True)
            self.supervisor = Supervisor(process_specs(self.cfg, self.record),
                                         log_dir=self.log_dir)
            if self.cfg.scenario.bank.moving:
                self.bank = BankFollower(self.cfg.scenario, self.cfg.run_id,
                                         self.cfg.fusion_ids, self.supervisor,
                                         self.newcomer_spec)
                self.bus.subscribe(wire.fusion_banks_expr(self.cfg.vehicle), self.bank.on_bank)
                # the replicas' posteriors, on which the follower replays the rule
                self.bus.subscribe(wire.fusion_controls_expr(self.cfg.vehicle),
                                   self.bank.on_control)
            self.supervisor.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.supervisor is not None:
            self.supervisor.stop()
        if self.bus is not None:
            self.bus.close()

    def _on_progress(self, key: str, payload: bytes) -> None:  # zenoh thread: no bus calls
        m = wire.try_decode(wire.decode_measurement, payload, None, run=self.cfg.run_id)
        if m is not None and self._clock.observe(m.k, time.monotonic()):
            self.tick = m.k
            self._tick_event.set()

    def newcomer_spec(self, added: wire.BankSlot, join_tick: int, index: int) -> ProcessSpec:
        """A moving bank's newcomer on this run's mesh (:mod:`pac.deploy.bank`); in the
        security profile it holds slot ``index`` with the retired worker's certificate."""
        theta = dict(added.theta)
        loop = self.cfg.loop()
        return ProcessSpec(
            f"worker-{added.id}",
            (sys.executable, "-m", "pac.cli", *worker_command.argv(
                WorkerConfig(loop, added.id, theta=theta, join_tick=join_tick,
                             slot=index if loop.slot_keys else None,
                             stats=service_stats_path(self.out, f"worker-{added.id}")))),
            group="worker", ident=spare_line(added.id, theta, join_tick,
                                             index if loop.slot_keys else None))

    def wait_tick(self, k: int, timeout: float) -> bool:
        """Wait until the loop has published tick ``k`` (bounded)."""
        end = time.monotonic() + timeout
        while self.tick < k:
            self._tick_event.clear()
            if self.tick >= k or not self._tick_event.wait(max(0.0, end - time.monotonic())):
                return self.tick >= k
        return True

    def wait(self, timeout: float | None = None, stop: threading.Event | None = None) -> int:
        """Until the plant finished (its exit code), applying faults on the way."""
        assert self.supervisor is not None
        sup = self.supervisor
        end = None if timeout is None else time.monotonic() + timeout
        pending = sorted(self.cfg.faults, key=lambda f: f.at_s)
        last_seen = -1
        while True:
            if pending:  # wake on the next progress sample, to signal at the fault's tick
                self._tick_event.clear()
                code = sup.wait_for("plant", timeout=0.0)
                if code is None and self.tick == last_seen:
                    self._tick_event.wait(0.05)
            else:
                code = sup.wait_for("plant", timeout=0.05)
            if self.bank is not None:
                self.bank.follow()
            if code is not None:
                self.plant_exit = code
                return code
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            if end is not None and time.monotonic() > end:
                raise TimeoutError(f"the plant did not finish within {timeout} s")
            tick = self.tick
            if tick != last_seen:
                last_seen = tick
                if self.on_tick is not None:
                    self.on_tick(tick)
            while pending and tick >= 0 and self.fault_clock() >= pending[0].at_s:
                self.apply_fault(pending.pop(0), tick)

    def fault_clock(self) -> float:
        """The scenario time faults are scheduled on (:func:`fault_time`): the plant's tick,
        and the wall clock while the plant is stopped."""
        rate = 1.0 if self.cfg.speed is None else self.cfg.speed
        return fault_time(max(self.tick, 0), self.cfg.scenario.dt, self.plant_stopped,
                          time.monotonic(), rate)

    def apply_fault(self, fault: Fault, tick: int) -> None:
        assert self.supervisor is not None
        pid = self.supervisor.pid(fault.target)
        if fault.action == "kill-for-good":
            self.supervisor.set_restart(fault.target, False)
        sent = time.monotonic()
        self.supervisor.signal(fault.target, _ACTIONS[fault.action])
        if fault.target == "plant":
            self.plant_stopped = (fault.at_s, sent) if fault.action == "stop" else None
        log.info("fault: %s %s (pid %s) at tick %d", fault.action, fault.target, pid, tick)
        self.faults_done.append({"target": fault.target, "action": fault.action,
                                 "at_s": fault.at_s, "tick": tick, "pid": pid,
                                 "sent_monotonic": sent})

    def result(self) -> Simulation:
        """The §6 arrays and summary of the finished run; also written to ``out``."""
        assert self.supervisor is not None
        loop = {
            "restarts": {spec: self.supervisor.restarts(spec)
                         for spec in self.supervisor.names()},
            "faults": self.faults_done,
            "mode": runtime.pace_name(self.cfg.speed),
            "fusion_replicas": self.cfg.fusion,
            "fusion_deadline_s": self.cfg.fusion_deadline_s,
            "plant_deadline_s": self.cfg.plant_deadline_s,
            "run_id": self.cfg.run_id,
            **service_refusals(self.out, [n for n in self.supervisor.names() if n != "plant"]),
        }
        return record_outputs(self.cfg.scenario, self.record, self.out, seed=self.cfg.seed,
                              loop=loop, wall_s=time.perf_counter() - self.started,
                              see=self.log_dir)


def record_outputs(sc: Scenario, record_path: Path, out: Path, *, seed: int,
                   loop: dict[str, Any], wall_s: float, see: Path | None = None) -> Simulation:
    """The §6 arrays and summary (engine ``distributed``) of a finished plant's record and its
    statistics beside it, written to ``out``: what ``pac run`` and ``pac plant --out`` write
    (docs/outputs.md). ``loop`` adds to the plant's statistics what only the caller knows
    (restarts, faults, mode, replicas, deadlines, run id); ``see`` is where to look when the
    record is missing or incomplete."""
    hint = "" if see is None else f"; see {see}"
    if not record_path.is_file():
        raise RuntimeError(f"the plant wrote no record ({record_path}){hint}")
    record = read_record(record_path)
    if not record.complete:
        raise RuntimeError(f"{record_path}: the plant's record ends at tick "
                           f"{len(record.arrays['t'])} without its end frame (the plant "
                           f"did not finish){hint}")
    r = record.arrays
    stats = outputs.read_json(stats_path(record_path))
    S = len(r["t"])
    if S != sc.steps:
        sc = sc.with_duration(S * sc.dt)
    u_des = desired_control(sc, r["z"][None], r["u"][None])
    arrays: dict[str, np.ndarray] = {
        "t": r["t"], "z": r["z"][None], "u": r["u"][None], "u_desired": u_des,
        "x_true": r["x_true"][None], "x_hat": r["x_hat"][None],
        "posterior": r["posterior"][None], "J_true": r["J_true"], "psi_cmd": r["psi_cmd"],
        **outputs.model_arrays(sc, reference_bank(sc)),
        "alive": r["alive"], "missed": r["missed"], "fallback": r["fallback"],
        "latency_s": r["latency_s"], "published_monotonic": r["published_monotonic"],
        "fusion_rejected": r["fusion_rejected"], "applied_fid": r["applied_fid"],
    }
    for name in ("bank_J", "bank_C", "bank_theta"):  # a moving bank: each slot's θ per tick
        if name in r:
            arrays[name] = r[name][None]
    x_all = np.concatenate([r["x_true"], r["x_final"][None]])  # with x(S) for eq. (4)
    cost = lq_cost(sc, x_all[None], r["u"][None], command_reference(sc))
    bank = ({} if not sc.bank.moving else  # the moves as the plant recorded them
            {"bank": {"moves": [{k: v for k, v in m.items()}
                                for m in stats.pop("bank_moves", [])]}})
    summary = summarize(sc, arrays, engine="distributed", mc=1, seed=seed, wall_s=wall_s,
                        costs={"adaptive": cost}, extra={"loop": {**stats, **loop}, **bank})
    outputs.write(out, arrays, summary)
    return Simulation(arrays, summary)


def run(cfg: RunConfig, *, timeout: float | None = None,
        on_tick: Callable[[int], None] | None = None,
        stop: threading.Event | None = None) -> Simulation:
    """Run the loop to the end and return its outputs."""
    with DistributedRun(cfg, on_tick=on_tick) as dr:
        code = dr.wait(timeout=timeout, stop=stop)
        if code == EXIT_RECORD_FAILED:
            raise files.OutputError(code, record_failed(dr.record, dr.log_dir))
        if code != 0:
            raise RuntimeError(f"the plant exited with code {code}; see {dr.log_dir}")
    return dr.result()



def record_failed(record: Path, log_dir: Path) -> str:
    """The one-line error of a run whose plant could not write its record (a full disk):
    the path, and the ticks it kept."""
    try:
        kept = len(read_record(record).arrays["t"])
    except (OSError, ValueError):
        kept = 0
    return (f"{record}: the plant could not write its record (a full disk or an I/O error; "
            f"exit code {EXIT_RECORD_FAILED}): {kept} ticks kept, no summary written; see "
            f"{log_dir / 'plant.log'}")
