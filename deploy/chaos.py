"""Chaos runs: random faults on random workers of a real-time distributed loop, and a report.

A chaos run is a ``pac run`` paced in real time (``speed`` times faster than dt, fusion's
deadline below the tick period as ``pac run`` requires, and a plant deadline of a whole second
so that the plant's clock, not a busy machine, drives the loop; as
``tests/system/test_distributed.py`` runs its paced tests) whose scenario lasts
``minutes`` of wall time. Meanwhile a seeded schedule sends real signals, by pid, to random
workers at random times (docs/deploy.md, "What each failure looks like"):

``kill``
    SIGKILL. Its liveliness token vanishes, fusion renormalizes over the others at once; the
    supervisor restarts it and it re-enters at the probability floor after a hand-off.
``stop``
    SIGSTOP, SIGCONT after a random hold shorter than the link lease (2 s): a hung worker. The
    token stays, fusion's deadline excludes it each tick; back, it resynchronizes.
``partition``
    SIGSTOP for a random hold longer than the link lease, then SIGCONT. This *emulates* a
    network partition on one host without namespaces: the peers' sessions stop hearing the
    worker, close the link after the lease and its token vanishes, as for a cut cable; after
    SIGCONT its session reconnects and the worker hands off. Unlike a real partition the
    cut-off side does not run meanwhile (real partitions between network namespaces are
    tested elsewhere).

At most ``max_concurrent`` workers are faulted at a time, and a worker is only faulted while
it is in the posterior (the ``alive`` set of the latest control) and ``settle_s`` after its
previous fault ended, so the bank never empties and every fault has a rejoin to measure; a
planned fault whose worker is not back yet is skipped (and counted).

The report (``report.json``) gives ticks, missed ticks, exclusions (ticks × workers excluded,
and how many fall outside every fault), rejoins (count, and latency from the end of each fault
-- the kill, or the SIGCONT -- to the plant's receipt of the first control with the worker in
the posterior again, from the plant's ``alive`` mask and control latency), restarts,
posterior sanity, and the rms heading error against the command compared with the
fault-free in-process engine on the same seed (``pac.engine.simulate.simulate``, ``mc=1``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from pac import files, runtime, wire
from pac.bus import BusConfig
from pac.core import Array, BoolArray, checks
from pac.core import scenario as scenario_mod
from pac.core.scenario import Scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig
from pac.engine.outputs import heading_rms
from pac.engine.result import Simulation
from pac.engine.simulate import simulate
from pac.runtime import option, positive_float, positive_int

log = logging.getLogger("pac.deploy.chaos")

KINDS: Final = ("kill", "stop", "partition")
#: The link lease of every session (BusConfig.lease_ms): a stop shorter than it is a hang, a
#: longer one makes the peers drop the link (a partition).
LEASE_S: Final = BusConfig().lease_ms / 1000.0
REPORT_NAME: Final = "report.json"


class ChaosConfigError(ValueError):
    """A :class:`ChaosConfig` field is invalid; the message names the field and the value."""


def kinds_argument(text: str) -> tuple[str, ...]:
    """``--kinds K[,K...]`` as argparse reads it: some of :data:`KINDS`."""
    out = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in out if k not in KINDS]
    if not out or bad:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of "
                                         f"{','.join(KINDS)}, got {text!r}")
    return out


def hold_argument(text: str) -> tuple[float, float]:
    """``MIN:MAX`` seconds as argparse reads it."""
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX seconds, got {text!r}") from None
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 0 < MIN <= MAX, got {text!r}")
    return lo, hi


def _hold_text(hold: tuple[float, float]) -> str:
    return f"{hold[0]!r}:{hold[1]!r}"


STOP_HOLD: Final = (0.2, 1.5)
PARTITION_HOLD: Final = (3.0, 8.0)


@dataclass(frozen=True)
class ChaosConfig:
    """Everything a chaos run depends on; each field that ``pac chaos`` sets carries its
    option (:func:`pac.runtime.option`), from which ``pac chaos`` builds its parser and
    :meth:`command_line` the command that reproduces the run.

    Attributes
    ----------
    scenario : built-in name or TOML path, over ``minutes · 60 · speed`` s
        (:meth:`~pac.core.scenario.Scenario.with_duration`: a square-wave command keeps
        switching over the whole run, the last truth segment lasts to the end).
    minutes : wall-clock length of the loop (startup and the report come on top).
    seed : noise seed of the plant (run 0 of ``pac simulate``) and of the fault schedule.
    out : output directory: ``report.json`` and ``run/`` (docs/architecture.md §6 outputs and
        the processes' logs).
    rate_per_min : mean faults per wall-clock minute (a Poisson schedule).
    kinds : fault kinds to draw from, cycled in seeded random order so each one occurs.
    speed : real time, this many times faster than dt.
    fusion : fusion replicas.
    fusion_deadline, plant_deadline : the loop's deadlines [s].
    stop_hold, partition_hold : (min, max) wall seconds a stop / a partition lasts.
    max_concurrent : workers faulted at the same time, at most.
    endpoint : where the run's mesh listens.
    warmup_s, cooldown_s : wall seconds without a new fault at the start and at the end.
    settle_s : a worker is left alone this long after its fault ends (restart, rejoin).
    startup_timeout : bound on starting the processes [s].
    """

    scenario: str = option("sim2", "built-in name (sim1, sim2) or TOML path",
                           metavar="SCENARIO", positional=True)
    minutes: float = option(1.0, "wall-clock length of the loop (default %(default)s)",
                            parse=positive_float)
    seed: int = option(0, "noise and fault-schedule seed (default %(default)s)")
    out: Path = option(Path("out/chaos"), "output directory", metavar="DIR", kind="command")
    rate_per_min: float = option(
        10.0, "mean faults per minute of wall time (default %(default)s)", flag="--rate",
        metavar="PER_MIN", parse=positive_float)
    kinds: tuple[str, ...] = option(
        KINDS, f"fault kinds among {','.join(KINDS)} (default all)", metavar="K[,K...]",
        parse=kinds_argument, text=",".join)
    speed: float = option(
        2.0, f"{runtime.option_of(RunConfig, 'speed').help} (default %(default)s)",
        parse=positive_float)
    fusion: int = option(RunConfig.fusion, "fusion replicas (default %(default)s)",
                         metavar="N", parse=positive_int)
    fusion_deadline: float = option(
        0.04, "fusion waits for reports this long (default %(default)s)", metavar="SECONDS",
        parse=positive_float)
    plant_deadline: float = option(
        1.0, "plant waits for u(k) this long (default %(default)s)", metavar="SECONDS",
        parse=positive_float)
    stop_hold: tuple[float, float] = option(
        STOP_HOLD, f"seconds a hung worker stays stopped (default "
                   f"{STOP_HOLD[0]:g}:{STOP_HOLD[1]:g})", metavar="MIN:MAX",
        parse=hold_argument, text=_hold_text)
    partition_hold: tuple[float, float] = option(
        PARTITION_HOLD, f"seconds an emulated partition lasts (default "
                        f"{PARTITION_HOLD[0]:g}:{PARTITION_HOLD[1]:g})", metavar="MIN:MAX",
        parse=hold_argument, text=_hold_text)
    max_concurrent: int = option(2, "workers faulted at once, at most (default %(default)s)",
                                 metavar="N", parse=positive_int)
    endpoint: str = option(RunConfig.endpoint, runtime.option_of(RunConfig, "endpoint").help,
                           metavar=runtime.option_of(RunConfig, "endpoint").metavar)
    warmup_s: float = 5.0
    cooldown_s: float = 12.0
    settle_s: float = 6.0
    startup_timeout: float = RunConfig.startup_timeout

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "kinds", tuple(self.kinds))
        with checks.reported_as(ChaosConfigError):
            self._check()

    def _check(self) -> None:
        for name in ("minutes", "rate_per_min", "speed", "fusion_deadline", "plant_deadline",
                     "settle_s", "startup_timeout"):
            checks.positive(getattr(self, name), f"ChaosConfig.{name}")
        for name in ("warmup_s", "cooldown_s"):
            checks.number(getattr(self, name), f"ChaosConfig.{name}", ge=0.0)
        if not self.kinds:
            raise checks.invalid("ChaosConfig.kinds", self.kinds, f"must be some of {KINDS}")
        for i, kind in enumerate(self.kinds):
            checks.choice(kind, f"ChaosConfig.kinds[{i}]", KINDS)
        for name in ("stop_hold", "partition_hold"):
            lo, hi = getattr(self, name)
            checks.positive(lo, f"ChaosConfig.{name}[0]")
            checks.number(hi, f"ChaosConfig.{name}[1]", ge=lo)
        if self.stop_hold[0] <= self.fusion_deadline:
            raise checks.invalid("ChaosConfig.stop_hold", self.stop_hold, f"a stop must outlast "
                                 f"the fusion deadline ({self.fusion_deadline} s)")
        if self.partition_hold[0] <= LEASE_S:
            raise checks.invalid("ChaosConfig.partition_hold", self.partition_hold,
                                 f"a partition must outlast the link lease ({LEASE_S} s)")
        for name in ("max_concurrent", "fusion"):
            checks.integer(getattr(self, name), f"ChaosConfig.{name}", ge=1)
        if self.plant_deadline <= self.fusion_deadline:
            raise checks.invalid("ChaosConfig.plant_deadline", self.plant_deadline,
                                 f"must be > fusion_deadline ({self.fusion_deadline})")

    @property
    def wall_s(self) -> float:
        return 60.0 * self.minutes

    @property
    def duration_s(self) -> float:
        """Scenario length: ``minutes`` of wall time at ``speed``."""
        return self.wall_s * self.speed

    def command_line(self) -> str:
        """The ``pac chaos`` command that reproduces this run: every option that is not its
        default (``pac chaos`` reads it back as this config)."""
        return shlex.join(["pac", *self.argv()])

    def argv(self) -> list[str]:
        """``chaos SCENARIO ... --out DIR``: what ``pac chaos`` reads back as this config (the
        fields of no option, ``warmup_s`` ..., are not on it)."""
        given = [f.name for f, _ in runtime.options(ChaosConfig) if f.name != "out"]
        return ["chaos", *runtime.fields_argv(self, given), "--out", str(self.out)]


@dataclass(frozen=True)
class PlannedFault:
    """One fault of the schedule: ``kind`` on ``target`` at scenario time ``at_s``, lasting
    ``hold_s`` wall seconds (0 for a kill)."""

    at_s: float
    target: str
    kind: str
    hold_s: float = 0.0


def plan_faults(cfg: ChaosConfig, workers: Sequence[str]) -> list[PlannedFault]:
    """The seeded schedule: Poisson arrivals over the wall-clock window, kinds cycled in
    random order, targets drawn among the workers left alone at that moment.

    Wall time t maps to scenario time t · speed (the nominal pace of the loop)."""
    rng = np.random.default_rng([cfg.seed, 0xC4A05])
    busy_until = {w: -math.inf for w in workers}
    out: list[PlannedFault] = []
    kinds: list[str] = []
    t = cfg.warmup_s
    end = cfg.wall_s - cfg.cooldown_s
    while True:
        t += float(rng.exponential(60.0 / cfg.rate_per_min))
        if t >= end:
            return out
        free = [w for w in workers if busy_until[w] <= t]
        if len(workers) - len(free) >= cfg.max_concurrent or not free:
            continue
        if not kinds:
            kinds = [str(k) for k in rng.permutation(list(cfg.kinds))]
        kind = kinds.pop(0)
        hold = 0.0
        if kind == "stop":
            hold = float(rng.uniform(*cfg.stop_hold))
        elif kind == "partition":
            hold = float(rng.uniform(*cfg.partition_hold))
        target = str(free[int(rng.integers(len(free)))])
        busy_until[target] = t + hold + cfg.settle_s
        out.append(PlannedFault(at_s=round(t * cfg.speed, 3), target=target, kind=kind,
                                hold_s=round(hold, 3)))


@dataclass
class AppliedFault:
    """A fault as it happened (monotonic clock, comparable with ``published_monotonic``)."""

    kind: str
    target: str
    planned_at_s: float
    hold_s: float
    tick: int
    pid: int | None
    sent_monotonic: float
    cont_monotonic: float | None = None

    @property
    def end_monotonic(self) -> float:
        """When the fault ended: the kill itself, or the SIGCONT."""
        return self.cont_monotonic if self.cont_monotonic is not None else self.sent_monotonic


@dataclass
class ChaosResult:
    """What :func:`run` returns: the report (also written to ``out/report.json``), the run's
    outputs and the in-process reference."""

    report: dict[str, Any]
    sim: Simulation
    reference: Simulation
    faults: list[AppliedFault] = field(default_factory=list)


class _Driver:
    """Applies the schedule to a running :class:`DistributedRun` (the caller's thread)."""

    def __init__(self, cfg: ChaosConfig, dr: DistributedRun, plan: list[PlannedFault],
                 on_fault: Callable[[AppliedFault], None] | None) -> None:
        self.cfg, self.dr = cfg, dr
        self.pending = sorted(plan, key=lambda f: f.at_s)
        self.applied: list[AppliedFault] = []
        self.skipped: list[dict[str, Any]] = []
        self.conts: list[tuple[float, AppliedFault]] = []  # (monotonic due, stopped fault)
        self.left_alone_until: dict[str, float] = {}
        self.on_fault = on_fault
        self.in_posterior: frozenset[str] = frozenset()  # alive set of the latest control
        self._control_k = -1
        assert dr.bus is not None
        dr.bus.subscribe(wire.fusion_controls_expr(dr.cfg.vehicle), self._on_control)

    def _on_control(self, key: str, payload: bytes) -> None:  # zenoh thread: no bus calls
        c = wire.try_decode(wire.decode_fusion_control, payload, None, run=self.dr.cfg.run_id)
        if c is not None and c.k >= self._control_k:
            self._control_k, self.in_posterior = c.k, frozenset(c.alive)

    def step(self) -> None:
        now = time.monotonic()
        for due, fault in [c for c in self.conts if c[0] <= now]:
            self.conts.remove((due, fault))
            self._cont(fault)
        tick = self.dr.tick
        while self.pending and tick >= 0 and self.dr.fault_clock() >= self.pending[0].at_s:
            self._apply(self.pending.pop(0), tick)

    def _apply(self, planned: PlannedFault, tick: int) -> None:
        sup = self.dr.supervisor
        assert sup is not None
        name = f"worker-{planned.target}"
        now = time.monotonic()
        why = ("within settle_s of its previous fault"
               if self.left_alone_until.get(name, -math.inf) > now
               else "not running (restarting)" if not sup.alive(name)
               else "not in the posterior (yet)" if planned.target not in self.in_posterior
               else None)
        if why is not None:
            self.skipped.append({**asdict(planned), "tick": tick, "why": why})
            return
        action = "kill" if planned.kind == "kill" else "stop"
        try:
            self.dr.apply_fault(Fault(name, action, planned.at_s), tick)
        except ProcessLookupError:
            self.skipped.append({**asdict(planned), "tick": tick, "why": "not running"})
            return
        done = self.dr.faults_done[-1]
        fault = AppliedFault(planned.kind, planned.target, planned.at_s, planned.hold_s, tick,
                             done["pid"], done["sent_monotonic"])
        self.applied.append(fault)
        self.left_alone_until[name] = now + planned.hold_s + self.cfg.settle_s
        if action == "stop":
            self.conts.append((now + planned.hold_s, fault))
        if self.on_fault is not None:
            self.on_fault(fault)

    def _cont(self, fault: AppliedFault) -> None:
        tick = max(self.dr.tick, 0)
        try:
            self.dr.apply_fault(Fault(f"worker-{fault.target}", "cont",
                                      tick * self.dr.cfg.scenario.dt), tick)
        except ProcessLookupError:  # cannot happen to a stopped process; be safe anyway
            log.warning("SIGCONT: worker-%s is gone", fault.target)
            return
        fault.cont_monotonic = self.dr.faults_done[-1]["sent_monotonic"]

    def release(self) -> None:
        """SIGCONT every worker still stopped (the loop ended during its hold)."""
        for _, fault in self.conts:
            self._cont(fault)
        self.conts.clear()


def run(cfg: ChaosConfig, *, stop: threading.Event | None = None,
        on_fault: Callable[[AppliedFault], None] | None = None) -> ChaosResult:
    """Run the chaos loop, compare it with the in-process engine, write and return the
    report. Raises TimeoutError if the loop does not finish in twice its wall time (plus the
    startup bound), KeyboardInterrupt if ``stop`` is set."""
    t_start = time.monotonic()
    sc = scenario_mod.load(cfg.scenario, cfg.duration_s)
    run_cfg = RunConfig(scenario=sc, out=cfg.out / "run", seed=cfg.seed, endpoint=cfg.endpoint,
                        speed=cfg.speed, fusion=cfg.fusion,
                        fusion_deadline=cfg.fusion_deadline, plant_deadline=cfg.plant_deadline,
                        startup_timeout=cfg.startup_timeout,
                        hypotheses_per_worker=1)  # its faults target one hypothesis each
    plan = plan_faults(cfg, sc.hypothesis_ids)
    log.info("chaos: %s over %g s (x%g: %.1f min of wall time), %d faults planned", sc.name,
             sc.duration, cfg.speed, cfg.minutes, len(plan))
    bound = 2.0 * cfg.wall_s + cfg.startup_timeout + 30.0
    with DistributedRun(run_cfg) as dr:
        sup = dr.supervisor
        assert sup is not None
        driver = _Driver(cfg, dr, plan, on_fault)
        end = time.monotonic() + bound
        try:
            while True:
                code = sup.wait_for("plant", timeout=0.02)
                if code is not None:
                    dr.plant_exit = code
                    break
                if stop is not None and stop.is_set():
                    raise KeyboardInterrupt
                if time.monotonic() > end:
                    raise TimeoutError(f"the chaos loop did not finish within {bound:.0f} s")
                driver.step()
        finally:
            driver.release()
    if dr.plant_exit != 0:
        raise RuntimeError(f"the plant exited with code {dr.plant_exit}; see {dr.log_dir}")
    sim = dr.result()
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False)
    names = sup.names()
    processes = {
        "all_ended": sup.finished() and all(sup.pid(n) is None for n in names),
        "returncodes": {n: sup.returncode(n) for n in names},
        "tracebacks_in_logs": sum(p.read_text(errors="replace").count("Traceback")
                                  for p in dr.log_dir.glob("*.log")),
    }
    report = build_report(cfg, sc, sim, ref, driver.applied, driver.skipped, plan, processes,
                          wall_s=time.monotonic() - t_start)
    write_report(cfg.out / REPORT_NAME, report)
    return ChaosResult(report, sim, ref, driver.applied)


# ----------------------------------------------------------------------------- analysis


def distribution(values: Sequence[float]) -> dict[str, float | int | None]:
    """n, min, p50, p90, max and mean of ``values`` (None when empty)."""
    if not values:
        return {"n": 0, "min": None, "p50": None, "p90": None, "max": None, "mean": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "min": float(a.min()), "p50": float(np.percentile(a, 50)),
            "p90": float(np.percentile(a, 90)), "max": float(a.max()), "mean": float(a.mean())}


#: A faulted worker that is still in the posterior this many ticks after the fault was never
#: excluded (a spare reported in its name in time); a later exclusion is another event's.
EXCLUSION_WINDOW_TICKS: Final = 10


def fault_outcome(fault: AppliedFault, alive: BoolArray,
                  published: Array,
                  received: Array) -> dict[str, Any]:
    """Exclusion and rejoin of one fault's worker, from its column of the ``alive`` mask.

    ``alive`` is (S,) for the worker, ``published`` when each z(k) went out and ``received``
    when the plant got the control of tick k (monotonic). The fault's tick is the one in
    flight when it was sent (the last published before it). Rejoin latency: from the end of
    the fault (the kill, or the SIGCONT) to the plant's receipt of the first control with the
    worker in the posterior again (that tick may have been published before the SIGCONT: a
    worker let go during fusion's wait for its report is back in that very tick).
    """
    k0 = max(0, int(np.searchsorted(published, fault.sent_monotonic)) - 1)
    out: dict[str, Any] = {"kind": fault.kind, "target": fault.target, "tick": k0,
                           "hold_s": fault.hold_s, "excluded_from": None, "rejoined_at": None,
                           "excluded_ticks": 0, "rejoin_latency_s": None}
    gone = np.flatnonzero(~alive[k0:k0 + EXCLUSION_WINDOW_TICKS])
    if not gone.size:  # a spare took the killed worker's id before fusion left it out
        return out
    k_ex = k0 + int(gone[0])
    back = np.flatnonzero(alive[k_ex:])
    out["excluded_from"] = k_ex
    if not back.size:
        out["excluded_ticks"] = int(alive.size - k_ex)
        return out
    k_back = k_ex + int(back[0])
    out.update(rejoined_at=k_back, excluded_ticks=k_back - k_ex,
               rejoin_latency_s=float(received[k_back] - fault.end_monotonic))
    return out


def build_report(cfg: ChaosConfig, sc: Scenario, sim: Simulation, ref: Simulation,
                 applied: list[AppliedFault], skipped: list[dict[str, Any]],
                 plan: list[PlannedFault], processes: dict[str, Any], *,
                 wall_s: float) -> dict[str, Any]:
    """The JSON-ready report of a finished chaos run (see the module docstring)."""
    ids = sc.hypothesis_ids
    loop = sim.summary["loop"]
    alive = np.asarray(sim["alive"], dtype=bool)
    published = np.asarray(sim["published_monotonic"], dtype=float)
    latency = np.asarray(sim["latency_s"], dtype=float)
    received = published + np.where(np.isfinite(latency), latency, 0.0)
    excluded = ~alive
    outcomes = [fault_outcome(f, alive[:, ids.index(f.target)], published, received)
                for f in applied]
    in_fault = np.zeros_like(excluded)
    for o in outcomes:
        if o["excluded_from"] is not None:
            stop = o["rejoined_at"] if o["rejoined_at"] is not None else len(published)
            in_fault[o["excluded_from"]:stop, ids.index(o["target"])] = True
    transitions = excluded[:-1] & alive[1:]
    latencies = {kind: [o["rejoin_latency_s"] for o in outcomes
                        if o["kind"] == kind and o["rejoin_latency_s"] is not None]
                 for kind in KINDS}
    kills = {f"worker-{w}": sum(1 for f in applied if f.kind == "kill" and f.target == w)
             for w in ids}
    restarts = {k: int(v) for k, v in loop["restarts"].items()}
    post = np.asarray(sim["posterior"])[0]
    fallback = np.asarray(sim["fallback"], dtype=bool)
    missed = np.asarray(sim["missed"], dtype=bool)  # no posterior: NaN (a gap)
    row_err = np.abs(post.sum(axis=1) - 1.0)[~fallback & ~missed]
    x, x_ref = np.asarray(sim["x_true"])[0], np.asarray(ref["x_true"])[0]
    psi = np.asarray(sim["psi_cmd"])
    rms, rms_ref = heading_rms(x, psi), heading_rms(x_ref, np.asarray(ref["psi_cmd"]))
    return {
        "command": cfg.command_line(),
        "config": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
                   "lease_s": LEASE_S},
        "scenario": {"name": sc.name, "source": sc.source, "duration_s": sc.duration,
                     "dt": sc.dt, "steps": sc.steps, "speed": cfg.speed,
                     "period_s": sc.dt / cfg.speed},
        "wall_s": wall_s,
        "run_id": loop["run_id"],
        "ticks": int(loop["ticks"]),
        "ticks_expected": sc.steps,
        "missed_ticks": int(loop["missed_ticks"]),
        "fallback_ticks": int(loop["fallback_ticks"]),
        "latency_s": loop["latency_s"],
        "faults": {
            "planned": len(plan),
            "applied": {k: sum(1 for f in applied if f.kind == k) for k in KINDS},
            "skipped": len(skipped),
            "list": outcomes,
            "skipped_list": skipped,
        },
        "exclusions": {
            "worker_ticks": int(excluded.sum()),
            "by_worker": {w: int(excluded[:, i].sum()) for i, w in enumerate(ids)},
            "outside_faults": int((excluded & ~in_fault).sum()),
        },
        "rejoins": {
            "count": int(transitions.sum()),
            "by_worker": {w: int(transitions[:, i].sum()) for i, w in enumerate(ids)},
            "never_excluded": sum(1 for o in outcomes if o["excluded_from"] is None),
            "never_rejoined": sum(1 for o in outcomes
                                  if o["excluded_from"] is not None and o["rejoined_at"] is None),
            "latency_s": {"all": distribution([v for vs in latencies.values() for v in vs]),
                          **{k: distribution(v) for k, v in latencies.items()}},
        },
        "restarts": restarts,
        "unexpected_restarts": {k: v - kills.get(k, 0) for k, v in restarts.items()
                                if v != kills.get(k, 0)},
        "posterior": {"max_row_sum_error": float(row_err.max()) if row_err.size else 0.0,
                      "fallback_rows": int(fallback.sum())},
        "heading_rms_deg": {"chaos": rms, "reference": rms_ref, "ratio": rms / rms_ref,
                            "deviation_from_reference": heading_rms(x, x_ref[:, 0])},
        "processes": processes,
        "outputs": str(cfg.out / "run"),
    }


def write_report(path: Path, report: dict[str, Any]) -> None:
    files.write_text(path, json.dumps(report, indent=2) + "\n")


def describe(report: dict[str, Any]) -> list[str]:
    """A few lines for a terminal."""
    r = report
    lat = r["rejoins"]["latency_s"]

    def dist(d: dict[str, Any]) -> str:
        if not d["n"]:
            return "none"
        return f"n={d['n']} p50 {d['p50']:.2f} s, p90 {d['p90']:.2f} s, max {d['max']:.2f} s"

    h = r["heading_rms_deg"]
    return [
        f"chaos {r['scenario']['name']}: {r['ticks']}/{r['ticks_expected']} ticks, "
        f"{r['missed_ticks']} missed, {r['fallback_ticks']} fallback, in {r['wall_s']:.0f} s",
        f"  faults: {r['faults']['applied']} applied, {r['faults']['skipped']} skipped",
        f"  exclusions: {r['exclusions']['worker_ticks']} worker-ticks "
        f"({r['exclusions']['outside_faults']} outside any fault)",
        f"  rejoins: {r['rejoins']['count']}; latency {dist(lat['all'])}",
        *(f"    {k}: {dist(lat[k])}" for k in KINDS),
        f"  restarts: {sum(r['restarts'].values())} "
        f"(unexpected: {r['unexpected_restarts'] or 'none'})",
        f"  heading rms: {h['chaos']:.3f} deg vs {h['reference']:.3f} fault-free "
        f"(ratio {h['ratio']:.3f})",
        f"  processes all ended: {r['processes']['all_ended']}; tracebacks in logs: "
        f"{r['processes']['tracebacks_in_logs']}",
    ]
