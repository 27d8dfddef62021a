"""Benchmark of the distributed loop (``pac.deploy.run``: plant, workers and fusion as OS
processes).

    .venv/bin/python bench/bench_loop.py                 # full run (~4 min), writes the docs
    .venv/bin/python bench/bench_loop.py --quick         # smoke test (~1 min), to a tmp dir
    .venv/bin/python bench/bench_loop.py --out-dir DIR   # DIR/benchmarks.md, DIR/figures/

1. Zenoh's own round trip on loopback, in this run: the bench process publishes a small msgpack
   payload (an encoded ``wire.Measurement``), an echo process (its own session) sends it back;
   RTT percentiles over 2000 round trips. Four receive paths: zenoh's FIFO channel read by the
   main thread ("zenoh"; no timed receive, so no service can use it), ``pac.bus``
   ``subscribe_queue`` (zenoh-python's callback thread -> ``EventQueue`` on a
   ``queue.SimpleQueue`` -> main thread: what every service uses), the path before it
   ("before": the same thread -> the ``EventQueue`` of :data:`CONDITION_QUEUE_REV`, a deque
   under a ``threading.Condition``, checked out by ``baseline.checkout``), and a non-indirect
   callback on zenoh's network thread into the same ``EventQueue`` ("direct").
2. The loop in lockstep for 4, 8, 16, 32 workers (1 fusion replica; 2 for 4 workers): tick
   rate from the plant record's ``published_monotonic`` (startup excluded), the plant's
   measurement->control latency, missed ticks, and the CPU each process spent per tick
   (``/proc``: main thread, zenoh's runtime threads, the callback thread). Then real time at
   speed 1 (10 Hz) with 16 workers.
3. Where the time goes: microbenchmarks of each step of a tick (decode/validate, Kalman step,
   fusion, encode, queue hand-off), and a lockstep run where the plant, the fusion and one
   worker run under cProfile in their own processes (a wrapper around ``pac.cli``).
4. ``figures/loop_scaling.png`` and the section "## Distributed loop" of ``benchmarks.md``
   in docs/ (other sections of that file are left untouched); the section's text is
   ``bench/templates/loop.md`` (and ``loop_why.md`` while a target is not met).

Every process started here is ended by pid (the supervisor of ``pac.deploy.run`` for the loop, the
echo process here), every zenoh session is closed, and every port comes from
``pac.bus.free_tcp_port``.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import dataclasses
import json
import math
import os
import pstats
import re
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import baseline  # bench/ is on sys.path when run as a script
import msgspec
import numpy as np
import report
from report import ms, us

import pac.bus
import pac.deploy.run as pac_run
from pac import wire
from pac.bus import EventQueue, ZenohBus, free_tcp_port, loopback_config
from pac.bus.linger import GUARD_PERIOD_S, clear_tcp_linger
from pac.core.scenario import Scenario
from pac.core.scenario import load as load_scenario
from pac.deploy.run import DistributedRun, RunConfig
from pac.deploy.supervisor import ProcessSpec

TARGET_RATE = 1000.0  # ticks/s, 4 workers, lockstep
TARGET_RTT_RATIO = 5.0  # tick period <= 5 zenoh round trips
TARGET_P99_S = 0.005  # real time, 10 Hz, 16 workers
PING_KEY, PONG_KEY, ECHO_TOKEN = "bench/loop/ping", "bench/loop/pong", "bench/loop/alive/echo"
PROFILED = ("plant", "fusion-a", "worker-h0")
MACHINE = ("nproc", "cpu", "python", "eclipse-zenoh", "msgpack", "numpy", "platform")


@dataclasses.dataclass(frozen=True)
class Config:
    quiet_wait: float  # before each case, wait at most this long for an idle machine [s]
    round_trips: int
    lockstep: tuple[tuple[int, int, int], ...]  # (workers, fusion replicas, ticks)
    realtime: tuple[int, float]  # (workers, seconds) at speed 1
    profile_ticks: int
    micro_n: int


FULL = Config(quiet_wait=15.0, round_trips=2000,
              lockstep=((4, 1, 1000), (4, 2, 1000), (8, 1, 600), (16, 1, 400), (32, 1, 300)),
              realtime=(16, 20.0), profile_ticks=800, micro_n=2000)
QUICK = Config(quiet_wait=0.0, round_trips=300, lockstep=((4, 1, 150), (4, 2, 150), (8, 1, 100)),
               realtime=(4, 3.0), profile_ticks=150, micro_n=200)


# --------------------------------------------------------------------------- helpers


def cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def grid_scenario(n: int, ticks: int, directory: Path) -> Scenario:
    """sim1 with the bank J0·linspace(1, 4, n), ids h0..h{n-1}, written to TOML."""
    text = resources.files("pac.core.scenarios").joinpath("sim1.toml").read_text()
    factors = ", ".join(repr(float(f)) for f in np.linspace(1.0, 4.0, n))
    ids = ", ".join(f'"h{i}"' for i in range(n))
    text, n1 = re.subn(r"(?m)^J_factors = .*$", f"J_factors = [{factors}]", text)
    text, n2 = re.subn(r"(?m)^ids = .*$", f"ids = [{ids}]", text)
    assert n1 == n2 == 1, "sim1.toml changed shape: update grid_scenario"
    text = re.sub(r'(?m)^name = .*$', f'name = "bench-{n}"', text)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"bench_{n}.toml"
    path.write_text(text)
    return load_scenario(path).with_duration(ticks * 0.1)


def probe_payload() -> bytes:
    """What the round trip sends: an encoded ``wire.Measurement``."""
    return wire.Measurement(run="bench0000000", epoch=1, k=12345, t=1234.5, z=1.25, u_applied=-0.5,
                            psi_cmd=10.0).encode()


# --------------------------------------------------------------------------- 1. round trip


#: The commit whose ``pac/bus.py`` (a module that imports nothing of ``pac``) handed samples
#: over in a deque under a ``threading.Condition``: the parent of 83fa6d0, which put
#: ``EventQueue`` on ``queue.SimpleQueue``. The "before" receive path uses its ``EventQueue``.
CONDITION_QUEUE_REV = baseline.DEFAULT_REV


def condition_queue(bus_file: Path) -> Any:
    """An ``EventQueue`` of the baseline's ``pac/bus.py`` at ``bus_file``."""
    return baseline.module(bus_file, "pac_bus_before").EventQueue(4096)


def _subscribe(bus: ZenohBus, key: str, mode: str, before: Path
               ) -> tuple[Callable[[float], bytes | None], Callable[[], None]]:
    """A receive function ``get(timeout) -> payload | None`` and a close function; ``before``
    is the baseline's ``pac/bus.py`` (the "before" path's queue)."""
    import zenoh

    if mode == "bus":
        q = bus.subscribe_queue(key, maxsize=4096)
        return (lambda t: (s.payload if (s := q.get(t)) is not None else None)), q.close
    if mode == "before":  # the receive path before: zenoh's indirect thread, a Condition queue
        cq = condition_queue(before)
        sub = bus.session.declare_subscriber(key, zenoh.handlers.Callback(
            lambda s: cq.put(s.payload.to_bytes())))
        return cq.get, sub.undeclare
    if mode == "direct":  # the callback on zenoh's network thread, into pac.bus's queue
        dq: EventQueue[bytes] = EventQueue(4096)
        sub = bus.session.declare_subscriber(key, zenoh.handlers.Callback(
            lambda s: dq.put(s.payload.to_bytes()), indirect=False))
        return dq.get, sub.undeclare
    fifo = bus.session.declare_subscriber(key)  # zenoh's default FIFO channel

    def get(timeout: float) -> bytes | None:
        try:
            return fifo.recv().payload.to_bytes()  # blocks; a watchdog undeclares on a stall
        except Exception:  # undeclared by the watchdog
            return None

    return get, fifo.undeclare


def echo_main(mode: str, port: int, before: Path) -> int:
    """The echo side (a child process): send every ping back, then report CPU per echo."""
    bus = ZenohBus(loopback_config(port, listen=False))
    try:
        get, close = _subscribe(bus, PING_KEY, mode, before)
        bus.declare_token(ECHO_TOKEN)
        n, c0 = 0, cpu_self()
        while True:
            p = get(10.0)
            if p is None or p == b"stop":
                break
            if n == 200:
                c0 = cpu_self()
            n += 1
            bus.publish(PONG_KEY, p)
        close()
        print(json.dumps({"echo_cpu_per_rt_s": (cpu_self() - c0) / max(1, n - 200)}))
    finally:
        bus.close()
    return 0


@dataclasses.dataclass(frozen=True)
class RoundTrip:
    """Round trips through one receive path (both sides), seconds."""

    mode: str
    n: int
    p50: float
    p90: float
    p99: float
    min: float
    cpu_ping: float  # CPU of the pinger per round trip, all threads
    cpu_echo: float


def round_trip(mode: str, n: int, before: Path, warmup: int = 200) -> RoundTrip:
    """Round trips through the receive path ``mode`` on both sides (``before``: the baseline's
    ``pac/bus.py``)."""
    port = free_tcp_port()
    bus = ZenohBus(loopback_config(port, listen=True))
    proc: subprocess.Popen[str] | None = None
    stalled = threading.Event()  # set: the watchdog stops
    try:
        get, close = _subscribe(bus, PONG_KEY, mode, before)
        proc = subprocess.Popen([sys.executable, __file__, "--_echo", mode, str(port), str(before)],
                                stdout=subprocess.PIPE, text=True)
        end = time.monotonic() + 30
        while not bus.alive_keys(ECHO_TOKEN, timeout=0.5):
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError(f"echo process ({mode}) did not come up")
        bus.wait_for_subscribers(PING_KEY, 10.0)
        payload = probe_payload()
        progress = [0]

        def watchdog() -> None:  # a lost sample would block a FIFO recv() for good
            last = -1
            while not stalled.wait(5.0):
                if progress[0] == last:
                    close()
                    return
                last = progress[0]

        wd = threading.Thread(target=watchdog, daemon=True)
        wd.start()
        rtt = np.empty(n + warmup)
        c0 = 0.0
        for i in range(n + warmup):
            if i == warmup:
                c0 = cpu_self()
            t = time.perf_counter()
            bus.publish(PING_KEY, payload)
            if get(5.0) is None:
                raise RuntimeError(f"round trip {i} ({mode}): no echo")
            rtt[i] = time.perf_counter() - t
            progress[0] = i
        cpu = (cpu_self() - c0) / n
        stalled.set()
        wd.join()
        bus.publish(PING_KEY, b"stop")
        out, _ = proc.communicate(timeout=15)
        echo = json.loads(out.strip().splitlines()[-1])
        close()
        s = report.spread(rtt[warmup:])
        return RoundTrip(mode=mode, n=n, p50=s["p50"], p90=s["p90"], p99=s["p99"], min=s["min"],
                         cpu_ping=cpu, cpu_echo=echo["echo_cpu_per_rt_s"])
    finally:
        stalled.set()
        if proc is not None and proc.poll() is None:
            proc.kill()  # by pid
            proc.wait(5)
        bus.close()


# --------------------------------------------------------------------------- 2. the loop

_TCK = os.sysconf("SC_CLK_TCK")


def machine_busy() -> float:
    """CPU seconds the whole machine has spent busy (all cores), from /proc/stat."""
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [int(x) for x in f]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return (sum(v[:8]) - idle) / _TCK


def wait_quiet(max_wait: float, threshold: float = 0.5) -> float:
    """Wait (at most ``max_wait`` s) for a second in which the machine is busy less than
    ``threshold`` cores (others share it); returns the seconds waited."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < max_wait:
        b0, c0 = machine_busy(), time.monotonic()
        time.sleep(1.0)
        if (machine_busy() - b0) / (time.monotonic() - c0) < threshold:
            break
    return time.monotonic() - t0


def cpu_by_thread(pid: int) -> dict[str, float]:
    """CPU seconds of a process: main thread, zenoh runtime threads, other Python threads."""
    out = {"main": 0.0, "zenoh": 0.0, "pythreads": 0.0}
    base = Path(f"/proc/{pid}/task")
    try:
        main_comm = (base / str(pid) / "comm").read_text().strip()
        tids = os.listdir(base)
    except OSError:
        return out
    for tid in tids:
        try:
            comm = (base / tid / "comm").read_text().strip()
            stat = (base / tid / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        sec = (int(stat[11]) + int(stat[12])) / _TCK
        kind = ("main" if int(tid) == pid else "pythreads" if comm == main_comm else "zenoh")
        out[kind] += sec
    return out


@dataclasses.dataclass
class LoopResult:
    workers: int
    fusion: int
    mode: str
    ticks: int
    missed: int
    rate: float  # ticks/s over the plant's published_monotonic
    lat: dict[str, float]  # p50 p90 p99 max [s]
    wall_s: float
    startup_s: float
    cpu_per_tick: dict[str, dict[str, float]]  # role -> {main, zenoh, pythreads} [s]
    window_ticks: int
    other_load: float  # cores' worth of CPU used by other processes during the window
    load1: float  # 1-min load average at the end of the window
    short_ticks: int  # ticks fused without every worker (fusion's deadline instead)
    never_fused: list[str]  # workers that contributed to no tick at all


@contextlib.contextmanager
def profiled_roles(out_dir: Path) -> Iterator[None]:
    """Start the PROFILED processes of the next run through this file's ``--_profile``."""
    original = pac_run.process_specs

    def specs(cfg: RunConfig, record: Path) -> list[ProcessSpec]:
        out = []
        for s in original(cfg, record):
            if s.name in PROFILED and s.argv[1:3] == ("-m", "pac.cli"):
                s = dataclasses.replace(s, argv=(s.argv[0], __file__, "--_profile",
                                                 str(out_dir / f"{s.name}.prof"), *s.argv[3:]))
            out.append(s)
        return out

    pac_run.process_specs = specs
    try:
        yield
    finally:
        pac_run.process_specs = original


def run_loop(n: int, fusion: int, ticks: int, workdir: Path, *, lockstep: bool = True,
             speed: float = 1.0, profile: bool = False) -> LoopResult:
    sc = grid_scenario(n, ticks, workdir)
    cfg = RunConfig(scenario=sc, out=workdir / f"run_{n}_{fusion}_{'ls' if lockstep else 'rt'}",
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}",
                    speed=None if lockstep else speed, fusion=fusion, startup_timeout=120.0)
    timeout = 180.0 + (ticks * 0.1 / speed if not lockstep else ticks / 20.0)
    t0 = time.monotonic()
    with DistributedRun(cfg) as dr:
        assert dr.supervisor is not None
        sup = dr.supervisor
        ka, kb = ticks // 5, ticks - ticks // 5
        snaps: list[tuple[int, dict[str, dict[str, float]]]] = []
        clock: list[tuple[float, float]] = []
        for j, k in enumerate((ka, kb)):
            if not dr.wait_tick(k, timeout):
                raise RuntimeError(f"{n} workers: tick {k} not reached in {timeout} s")
            if profile:  # start / stop the profilers of profile_main (signals sent by pid)
                for name in PROFILED:
                    sup.signal(name, signal.SIGUSR2 if j else signal.SIGUSR1)
            pids = {name: sup.pid(name) for name in sup.names()}
            snaps.append((dr.tick, {name: cpu_by_thread(pid) for name, pid in pids.items()
                                    if pid is not None} | {"hub": cpu_by_thread(os.getpid())}))
            clock.append((time.monotonic(), machine_busy()))
        load1 = os.getloadavg()[0]
        code = dr.wait(timeout=timeout)
    if code != 0:
        raise RuntimeError(f"the plant exited with {code}; see {dr.log_dir}")
    sim = dr.result()
    wall = time.monotonic() - t0
    pm = sim["published_monotonic"]
    rate = (len(pm) - 1) / (pm[-1] - pm[0]) if len(pm) > 1 else float("nan")
    lat = sim["latency_s"][np.isfinite(sim["latency_s"])]
    (k_a, s_a), (k_b, s_b) = snaps
    dk = max(1, k_b - k_a)

    def role(name: str) -> str:
        return name.split("-")[0] if name != "hub" else "hub"

    per: dict[str, dict[str, float]] = {}
    counts: dict[str, int] = {}
    loop_cpu = 0.0
    for name, b in s_b.items():
        a = s_a.get(name)
        if a is None:
            continue
        loop_cpu += sum(b.values()) - sum(a.values())
        r = role(name)
        counts[r] = counts.get(r, 0) + 1
        acc = per.setdefault(r, {"main": 0.0, "zenoh": 0.0, "pythreads": 0.0})
        for kind in acc:
            acc[kind] += (b[kind] - a[kind]) / dk
    for r, acc in per.items():  # mean per process of the role
        for kind in acc:
            acc[kind] /= counts[r]
    loop = sim.summary["loop"]
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    return LoopResult(
        workers=n, fusion=fusion, mode="lockstep" if lockstep else f"real time x{speed:g}",
        ticks=int(loop["ticks"]), missed=int(loop["missed_ticks"]), rate=float(rate),
        lat={k: v for k, v in report.spread(lat).items() if k != "min"},
        wall_s=wall, startup_s=float(pm[0] - t0) if len(pm) else float("nan"),
        cpu_per_tick=per, window_ticks=dk,
        other_load=max(0.0, (clock[1][1] - clock[0][1] - loop_cpu)
                       / max(1e-9, clock[1][0] - clock[0][0])),
        load1=load1, short_ticks=int((~alive).any(axis=1).sum()),
        never_fused=[sc.hypothesis_ids[i] for i in np.flatnonzero(~alive.any(axis=0))])


def total_cpu(r: LoopResult) -> float:
    """CPU per tick of the whole loop (every process, including the hub)."""
    mult = {"plant": 1, "worker": r.workers, "fusion": r.fusion, "hub": 1}
    return sum(sum(v.values()) * mult.get(k, 1) for k, v in r.cpu_per_tick.items())


# --------------------------------------------------------------------------- 3. profile


@dataclasses.dataclass(frozen=True)
class Step:
    """One step of a tick measured alone."""

    who: str
    step: str
    seconds: float  # per call


Micro = dict[str, Step]  # by id: "step", "report_decode", "fuse_4", ...


def microbench(n_calls: int, sizes: tuple[int, ...], workdir: Path) -> Micro:
    """Seconds per step of a tick, in this process, nothing on the wire."""
    from pac.core.bank import hypothesis_sequences
    from pac.workers.hypothesis import HypothesisFilter

    rows: Micro = {}

    def timed(fn: Callable[[], Any], n: int = n_calls) -> float:
        return report.per_call(fn, n)

    sc = grid_scenario(4, 600, workdir)
    run = "bench0000000"
    mp = wire.Measurement(run=run, epoch=1,
        k=12, t=1.2, z=1.25, u_applied=-0.5, psi_cmd=10.0).encode()
    rows["meas_build"] = Step("plant", "build + encode Measurement (validated)", timed(
        lambda: wire.Measurement(run=run, epoch=1, k=12, t=1.2, z=1.25, u_applied=-0.5,
                                 psi_cmd=10.0).encode()))
    rows["truth_build"] = Step("plant", "build + encode Truth", timed(
        lambda: wire.Truth(run=run, epoch=1, k=12, t=1.2, x=(0.1, 0.2, 0.3),
                           theta={"J": 2560.0, "C": 150.0}).encode()))
    rows["meas_decode"] = Step("worker, fusion", "decode + validate Measurement",
                               timed(lambda: wire.decode_measurement(mp, run=run)))
    flt = HypothesisFilter(sc, sc.hypotheses[0], hypothesis_sequences(sc)[0])
    out = flt.step(0, 0.0, 0.0, 10.0)

    def step() -> None:  # past the finite horizon the steady-state gain: the same cost
        nonlocal out
        out = flt.step(flt.k + 1, 0.3, 0.1, 10.0)

    rows["step"] = Step("worker", "Kalman step + LQ control (HypothesisFilter.step)", timed(step))

    def build_report() -> wire.WorkerReport:
        return wire.WorkerReport(
            run=run, epoch=1, k=12, wid="h0", theta=flt.theta, loglik=out.loglik, u=out.u,
            x=(float(out.x[0]), float(out.x[1]), float(out.x[2])),
            P=tuple(tuple(float(v) for v in r) for r in 0.5 * (out.P + out.P.T)))

    rep = build_report()
    rp = rep.encode()
    rows["report_build"] = Step("worker", "build WorkerReport (validated)", timed(build_report))
    rows["report_encode"] = Step("worker", "encode WorkerReport", timed(rep.encode))
    rows["report_decode"] = Step("fusion", "decode + validate one WorkerReport",
                                 timed(lambda: wire.decode_worker_report(rp, run=run)))
    for n in sizes:
        rows.update(_micro_fusion(sc, rep, n, n_calls))
    # the hand-off every received sample goes through: callback thread -> EventQueue -> main
    a: EventQueue[int] = EventQueue()
    b: EventQueue[int] = EventQueue()
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            x = a.get(0.2)
            if x is not None:
                b.put(x)

    th = threading.Thread(target=echo, daemon=True)
    th.start()

    def hand_off() -> None:
        a.put(1)
        b.get(1.0)

    # the linger guard (pac.bus.linger): one pass every GUARD_PERIOD_S in every process
    pairs = []
    with socket.socket() as ls:
        ls.bind(("127.0.0.1", 0))
        ls.listen(64)
        try:
            for _ in range(34):  # the links of one process of the 32-worker mesh
                c = socket.create_connection(ls.getsockname())
                pairs += [c, ls.accept()[0]]
            rows["linger_guard"] = Step(
                f"every process, {1 / GUARD_PERIOD_S:g} × per s",
                "pac.bus.linger.clear_tcp_linger() (the linger guard's pass) with 68 TCP "
                "sockets open", timed(clear_tcp_linger, max(1, n_calls // 40)))
        finally:
            for sk in pairs:
                sk.close()
    rows["handoff"] = Step("every receiver", "EventQueue hand-off between two Python threads "
                           "(one way: half a round trip)", timed(hand_off) / 2)
    stop.set()
    th.join()
    return rows


def _micro_fusion(sc: Scenario, rep: wire.WorkerReport, n: int, n_calls: int) -> Micro:
    from pac.fusion.core import FusionCore

    ids = [f"h{i}" for i in range(n)]
    scn = dataclasses.replace(sc, hypotheses=tuple(
        dataclasses.replace(sc.hypotheses[0], id=i) for i in ids))
    core = FusionCore(scn, "a", rep.run)
    calls = max(1, n_calls // 4)
    batch = [(k, {i: msgspec.structs.replace(rep, wid=i, k=k) for i in ids})
             for k in range(3 * calls + 2)]
    it = iter(batch)
    fused = core.fuse(*next(it))
    t_fuse = report.per_call(lambda: core.fuse(*next(it)), calls, repeats=3)
    assert fused.state is not None
    state = fused.state
    cp = fused.control.encode()
    return {
        f"fuse_{n}": Step("fusion", f"FusionCore.fuse, {n} reports (incl. building the "
                          "validated control and state)", t_fuse),
        f"fusion_encode_{n}": Step(
            "fusion", f"encode FusionControl + FusionState, {n} workers",
            report.per_call(lambda: (fused.control.encode(), state.encode()), n_calls)),
        f"control_decode_{n}": Step(
            "plant", f"decode + validate FusionControl, {n} workers",
            report.per_call(lambda: wire.decode_fusion_control(cp, run=rep.run), n_calls)),
    }


_BUCKETS: tuple[tuple[str, str], ...] = (
    ("<method 'put' of 'builtins.Session' objects>", "zenoh put (and the bench's timing of it)"),
    ("pac/wire/", "wire: decode / validate / encode"),
    ("msgpack", "wire: decode / validate / encode"),
    ("pac/core/kalman.py", "numerics (Kalman, LQ, fusion)"),
    ("pac/core/lqg.py", "numerics (Kalman, LQ, fusion)"),
    ("pac/core/partition.py", "numerics (Kalman, LQ, fusion)"),
    ("fusion/core.py", "numerics (Kalman, LQ, fusion)"),
    ("workers/hypothesis.py", "numerics (Kalman, LQ, fusion)"),
    ("numpy", "numerics (Kalman, LQ, fusion)"),
    ("pac/bus/", "queue hand-off (EventQueue, waits, wakeups)"),
    ("threading.py", "queue hand-off (EventQueue, waits, wakeups)"),
    ("_thread.lock", "queue hand-off (EventQueue, waits, wakeups)"),
    ("plant/service.py", "service logic"),
    ("fusion/service.py", "service logic"),
    ("workers/service.py", "service logic"),
    ("plant/vehicle.py", "service logic"),
    ("bench_loop.py", "zenoh put (and the bench's timing of it)"),  # profile_main's wrapper
)
_INHERIT = ("<", "{")  # builtins (pstats names them <built-in ...>, <method ...>), <frozen abc>
_IDLE = ("<method 'acquire' of '_thread.lock' objects>",  # waits: not cost
         "<method 'get' of '_queue.SimpleQueue' objects>")


def _label(func: tuple[str, int, str]) -> str:
    file, line, name = func
    return f"{file}:{line}({name})" if file != "~" else name


def bucket_profile(path: Path, ticks: int) -> tuple[dict[str, float], float, float,
                                                     list[tuple[str, float]]]:
    """(seconds per tick by bucket, busy and blocked seconds per tick, top functions).

    Wall-clock cProfile of the main thread; blocking waits (lock acquire) count as "blocked",
    not as cost. Builtins are charged to their caller's bucket."""
    st = pstats.Stats(str(path))
    stats: dict[Any, Any] = st.stats  # type: ignore[attr-defined]
    memo: dict[Any, dict[str, float]] = {}

    def own(func: Any) -> str | None:
        label = _label(func)
        for pat, b in _BUCKETS:
            if pat in label:
                return b
        if label.startswith(_INHERIT):
            return None
        return "other Python"

    def shares(func: Any, depth: int = 0) -> dict[str, float]:
        """How a unit of ``func``'s own time divides among buckets (via callers if needed)."""
        if func in memo:
            return memo[func]
        b = own(func)
        if b is not None or depth > 20 or func not in stats:
            memo[func] = {b or "other Python": 1.0}
            return memo[func]
        memo[func] = {"other Python": 1.0}  # cycle guard
        callers = stats[func][4]
        total = sum(v[3] for v in callers.values()) or 1.0
        out: dict[str, float] = {}
        for caller, v in callers.items():
            w = (v[3] / total) if total else 0.0
            for bb, s in shares(caller, depth + 1).items():
                out[bb] = out.get(bb, 0.0) + w * s
        memo[func] = out or {"other Python": 1.0}
        return memo[func]

    acc: dict[str, float] = {}
    blocked = 0.0
    top: list[tuple[str, float]] = []
    for func, (_cc, _nc, tt, _ct, _callers) in stats.items():
        label = _label(func)
        if label.startswith(_IDLE):
            blocked += tt
            continue
        top.append((label, tt))
        for b, s in shares(func).items():
            acc[b] = acc.get(b, 0.0) + tt * s
    busy = sum(acc.values())
    top.sort(key=lambda x: -x[1])
    per_tick = {b: v / ticks for b, v in sorted(acc.items(), key=lambda x: -x[1])}
    return per_tick, busy / ticks, blocked / ticks, [(n, t / ticks) for n, t in top[:8]]


def profile_main(out: str, argv: list[str]) -> int:
    """A ``pac`` process whose main thread is profiled (cProfile, wall clock) from SIGUSR1 to
    SIGUSR2 (the measurement window, not the startup); the stats are written at exit, with
    the wall and CPU (``time.thread_time``) time of each ``ZenohBus.publish`` in that window
    in ``<out>.puts.json``."""
    from pac.cli import main as cli

    prof = cProfile.Profile()
    active = [False]
    puts: dict[str, list[tuple[float, float]]] = {}
    original = pac.bus.ZenohBus.publish

    def publish(self: ZenohBus, key: str, payload: bytes) -> None:
        c0, t0 = time.thread_time(), time.perf_counter()
        original(self, key, payload)
        if active[0]:
            kind = "worker report" if "/worker/" in key else key.rsplit("/", 1)[-1]
            puts.setdefault(kind, []).append((time.perf_counter() - t0,
                                              time.thread_time() - c0))

    def toggle(on: bool) -> None:
        active[0] = on
        (prof.enable if on else prof.disable)()

    pac.bus.ZenohBus.publish = publish
    signal.signal(signal.SIGUSR1, lambda s, f: toggle(True))
    signal.signal(signal.SIGUSR2, lambda s, f: toggle(False))
    try:
        code = cli.main(argv)
    finally:
        prof.disable()
        prof.dump_stats(out)
        Path(out + ".puts.json").write_text(json.dumps(
            {k: {"n": len(v), "wall_p50": float(np.median([w for w, _ in v])),
                 "cpu_p50": float(np.median([c for _, c in v]))} for k, v in puts.items()}))
    return code


@dataclasses.dataclass(frozen=True)
class RoleProfile:
    """One process of the profiled run: its main thread's seconds per tick of the window."""

    name: str
    buckets: dict[str, float]  # bucket -> seconds per tick, largest first
    busy: float
    blocked: float
    top: list[tuple[str, float]]  # (function, own seconds per tick)
    puts: dict[str, dict[str, float]]  # put of -> {n, wall_p50, cpu_p50}


def read_profiles(prof_dir: Path, ticks: int) -> dict[str, RoleProfile]:
    """The profiles profile_main wrote for the PROFILED processes."""
    out = {}
    for name in PROFILED:
        path = prof_dir / f"{name}.prof"
        if not path.is_file():
            print(f"  no profile for {name} ({path})")
            continue
        per, busy, blocked, top = bucket_profile(path, ticks)
        pj = Path(f"{path}.puts.json")
        puts = json.loads(pj.read_text()) if pj.is_file() else {}
        out[name] = RoleProfile(name=name, buckets=per, busy=busy, blocked=blocked, top=top,
                                puts=puts)
    return out


# --------------------------------------------------------------------------- 4. outputs


def figure(path: Path, loops: list[LoopResult], rt: LoopResult | None,
           rtt_p50: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import ScalarFormatter

    one = sorted((r for r in loops if r.fusion == 1), key=lambda r: r.workers)
    two = [r for r in loops if r.fusion == 2]
    N = np.array([r.workers for r in one])
    fig = Figure(figsize=(12, 4.0), layout="constrained")
    ax1, ax2, ax3 = fig.subplots(1, 3)
    ax1.plot(N, [r.rate for r in one], "o-", label="lockstep, 1 fusion replica")
    if two:
        ax1.plot([r.workers for r in two], [r.rate for r in two], "s", label="2 replicas")
    ax1.axhline(TARGET_RATE, color="tab:red", ls="--", lw=1, label="target (4 workers)")
    ax1.axhline(1.0 / (TARGET_RTT_RATIO * rtt_p50), color="tab:gray", ls=":", lw=1,
                label=f"1 / (5 zenoh RTT) = {1 / (TARGET_RTT_RATIO * rtt_p50):.0f}/s")
    ax1.set_xscale("log", base=2)
    ax1.set_yscale("log")
    ax1.yaxis.set_major_formatter(ScalarFormatter())
    ax1.set_xticks(N, [str(n) for n in N])
    ax1.set_xlabel("workers N")
    ax1.set_ylabel("ticks / s")
    ax1.set_title("lockstep tick rate")
    ax1.legend(fontsize=7)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.plot(N, [r.lat["p50"] * 1e3 for r in one], "o-", label="lockstep p50")
    ax2.plot(N, [r.lat["p99"] * 1e3 for r in one], "o--", label="lockstep p99")
    if rt is not None:
        ax2.plot([rt.workers], [rt.lat["p99"] * 1e3], "r*", ms=11,
                 label=f"real time 10 Hz p99 ({rt.workers} workers)")
        ax2.plot([rt.workers], [rt.lat["p50"] * 1e3], "rx", ms=8, label="real time p50")
    ax2.axhline(TARGET_P99_S * 1e3, color="tab:red", ls="--", lw=1, label="target p99 (real time)")
    ax2.set_xscale("log", base=2)
    ax2.set_yscale("log")
    ax2.yaxis.set_major_formatter(ScalarFormatter())
    ax2.set_xticks(N, [str(n) for n in N])
    ax2.set_xlabel("workers N")
    ax2.set_ylabel("measurement → control latency [ms]")
    ax2.set_title("latency (plant: z(k) published → u(k) in)")
    ax2.legend(fontsize=7)
    ax2.grid(True, which="both", alpha=0.3)
    parts = [("plant", lambda r: sum(r.cpu_per_tick.get("plant", {}).values())),
             ("workers (all)", lambda r: sum(r.cpu_per_tick.get("worker", {}).values())
              * r.workers),
             ("fusion", lambda r: sum(r.cpu_per_tick.get("fusion", {}).values())),
             ("hub (pac run)", lambda r: sum(r.cpu_per_tick.get("hub", {}).values()))]
    bottom = np.zeros(len(one))
    for name, f in parts:
        v = np.array([f(r) * 1e3 for r in one])
        ax3.bar([str(n) for n in N], v, bottom=bottom, label=name)
        bottom += v
    ax3.plot([str(n) for n in N], [2e3 / r.rate for r in one], "k_", ms=30, mew=2,
             label="2 cores × tick period")
    ax3.set_xlabel("workers N")
    ax3.set_ylabel("CPU per tick [ms]")
    ax3.set_title("CPU per lockstep tick, all processes")
    ax3.legend(fontsize=7)
    ax3.grid(True, axis="y", alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


# --------------------------------------------------------------------------- 4. text


@dataclasses.dataclass(frozen=True)
class Results:
    """Everything one run measured."""

    cfg: Config
    quick: bool
    info: dict[str, str]
    load_start: float
    load_end: float
    elapsed_s: float
    waited_s: float  # waiting for a quiet machine
    rtts: list[RoundTrip]
    loops: list[LoopResult]  # lockstep
    rt: LoopResult  # real time
    micro: Micro
    prof_run: LoopResult
    profiles: dict[str, RoleProfile]

    @property
    def rtt(self) -> float:
        """The zenoh p50 every ratio uses."""
        return next(r for r in self.rtts if r.mode == "zenoh").p50

    @property
    def r4(self) -> LoopResult:
        return next(r for r in self.loops if r.workers == 4 and r.fusion == 1)

    def targets(self) -> tuple[bool, bool, bool]:
        """(4 workers ≥ TARGET_RATE, tick ≤ TARGET_RTT_RATIO round trips, real-time p99)."""
        return (self.r4.rate >= TARGET_RATE,
                (1.0 / self.r4.rate) / self.rtt <= TARGET_RTT_RATIO,
                self.rt.lat["p99"] <= TARGET_P99_S and self.rt.workers == 16)


def table(header: list[str], rows: list[list[str]]) -> str:
    """The loop's tables: padded, every column left."""
    return report.table(header, rows, padded=True)


RECEIVE_PATHS = {"zenoh": "zenoh FIFO channel, recv() on the main thread",
                 "before": "before: zenoh callback thread → Condition queue → main",
                 "direct": "Callback(indirect=False) → pac.bus EventQueue → main",
                 "bus": "pac.bus subscribe_queue (callback thread → SimpleQueue → main)"}


def table_rtt(rtts: list[RoundTrip]) -> str:
    return table(["receive path (both sides)", "p50", "p90", "p99", "min",
                  "CPU / round trip, pinger + echo"],
                 [[RECEIVE_PATHS[r.mode], us(r.p50), us(r.p90), us(r.p99), us(r.min),
                   f"{us(r.cpu_ping)} + {us(r.cpu_echo)}"] for r in rtts])


def loop_line(r: LoopResult) -> str:
    """The progress line of one case."""
    if r.mode == "lockstep":
        return (f"  lockstep {r.workers:2d} workers, {r.fusion} fusion: {r.rate:7.1f} ticks/s, "
                f"p50 {ms(r.lat['p50'])}, p99 {ms(r.lat['p99'])}, missed {r.missed}, "
                f"wall {r.wall_s:.1f} s")
    return (f"  real time {r.workers} workers: p50 {ms(r.lat['p50'])}, p99 {ms(r.lat['p99'])}, "
            f"max {ms(r.lat['max'])}, missed {r.missed}/{r.ticks}")


def table_loops(loops: list[LoopResult], rtt: float) -> str:
    def row(r: LoopResult) -> list[str]:
        lockstep = r.mode == "lockstep"
        period = 1.0 / r.rate if lockstep else math.nan
        return [str(r.workers), str(r.fusion), r.mode, str(r.ticks),
                f"{r.rate:.1f}", ms(period) if lockstep else "100 ms (paced)",
                f"{period / rtt:.1f}" if lockstep else "",
                ms(r.lat["p50"]), ms(r.lat["p90"]), ms(r.lat["p99"]), ms(r.lat["max"]),
                str(r.missed), str(r.short_ticks), f"{r.startup_s:.1f} s",
                f"{r.other_load:.2f}"]

    return table(["workers", "fusion", "mode", "ticks", "ticks/s", "tick period",
                  "period / zenoh RTT", "latency p50", "p90", "p99", "max", "missed",
                  "short", "startup", "other load"], [row(r) for r in loops])


def table_cpu(loops: list[LoopResult]) -> str:
    def cell(r: LoopResult, role: str) -> str:
        c = r.cpu_per_tick.get(role)
        if not c:
            return ""
        return f"{us(sum(c.values()))} ({us(c['main'])} / {us(c['zenoh'])} / {us(c['pythreads'])})"

    return table(["workers", "fusion", "plant", "one worker", "one fusion replica",
                  "hub (pac run)", "all processes", "2 cores × period"],
                 [[str(r.workers), str(r.fusion), cell(r, "plant"), cell(r, "worker"),
                   cell(r, "fusion"), cell(r, "hub"), us(total_cpu(r)), us(2.0 / r.rate)]
                  for r in loops])


def table_steps(micro: Micro) -> str:
    return table(["who", "step", "µs per call"], [[s.who, s.step, us(s.seconds)]
                                                  for s in micro.values()])


def table_profile(profiles: dict[str, RoleProfile], base: LoopResult) -> str:
    """Table 3b: the buckets of each profiled process, next to its unprofiled main-thread CPU
    (``base``: the 4-worker lockstep case)."""
    buckets: list[str] = []
    for p in profiles.values():
        buckets += [b for b in p.buckets if b not in buckets]

    def share(name: str, b: str) -> str:
        p = profiles.get(name)
        if p is None or p.busy <= 0:
            return ""
        v = p.buckets.get(b, 0.0)
        return f"{us(v)} ({100 * v / p.busy:.0f} %)"

    def total(name: str, blocked: bool) -> str:
        p = profiles.get(name)
        return us(0 if p is None else p.blocked if blocked else p.busy)

    rows = [[b, *[share(n, b) for n in PROFILED]] for b in buckets]
    rows.append(["**busy, total**", *[total(n, False) for n in PROFILED]])
    rows.append(["blocked in waits (not cost)", *[total(n, True) for n in PROFILED]])
    rows.append(["main-thread CPU without profiler (/proc, table 2)",
                 us(base.cpu_per_tick.get("plant", {}).get("main")),
                 us(base.cpu_per_tick.get("fusion", {}).get("main")),
                 us(base.cpu_per_tick.get("worker", {}).get("main"))])
    return table(["main thread, µs per tick", *PROFILED], rows)


def top_functions(profiles: dict[str, RoleProfile]) -> str:
    return "\n".join(f"- {p.name}: " + "; ".join(
        f"`{re.sub(r'^.*/', '', label)}` {us(t)}" for label, t in p.top[:5])
        for p in profiles.values())


def table_puts(profiles: dict[str, RoleProfile]) -> str:
    return table(["process", "put of", "puts", "wall, median",
                  "CPU of the calling thread, median"],
                 [[p.name, kind, str(v["n"]), us(v["wall_p50"]), us(v["cpu_p50"])]
                  for p in profiles.values() for kind, v in p.puts.items()])


def table_targets(r: Results) -> str:
    ok_rate, ok_ratio, ok_rt = r.targets()
    r4, rt = r.r4, r.rt
    return table(["target", "measured", "verdict"], [
        [f"≥ {TARGET_RATE:.0f} ticks/s, 4 workers, lockstep", f"{r4.rate:.0f} ticks/s",
         report.verdict(ok_rate, r.quick)],
        [f"tick ≤ {TARGET_RTT_RATIO:.0f} × zenoh round trip",
         f"{(1.0 / r4.rate) / r.rtt:.1f} × ({ms(1 / r4.rate)} / {us(r.rtt)})",
         report.verdict(ok_ratio, r.quick)],
        ["p99 ≤ 5 ms, real time 10 Hz, 16 workers",
         f"p99 {ms(rt.lat['p99'])} with {rt.workers} workers, {rt.missed} of {rt.ticks} "
         "ticks missed", report.verdict(ok_rt, r.quick)]])


def anomaly(r: Results) -> str:
    """The cases with ticks fused after the fusion's deadline, if any."""
    cases = []
    silent = False
    for c in [*r.loops, r.rt]:
        if not c.short_ticks:
            continue
        wait = c.short_ticks * (0.1 if c.mode == "lockstep" else 0.05)
        run_s = c.ticks / c.rate if c.mode == "lockstep" else c.ticks * 0.1
        text = (f"{c.workers} workers ({c.mode}): {c.short_ticks} of {c.ticks} ticks fused "
                f"without every worker, about {wait:.1f} s of deadline waits in a "
                f"{run_s:.1f} s run")
        if c.never_fused:
            silent = True
            text += (f"; {len(c.never_fused)} workers ({', '.join(c.never_fused)}) contributed "
                     "to no tick at all although their liveliness tokens were present")
        cases.append(text)
    if not cases:
        return ""
    return (
        "\n\nTicks that waited for the fusion's deadline (1 s in lockstep, half a period in "
        "real time) for a worker whose token was present: " + "; ".join(cases) + ". "
        + ("A worker that is up but whose samples never arrive (here: some got no "
           "measurement after a while, the reports of others never reached the fusion) is "
           "waited for on every tick — the fusion cannot tell it from a slow one — so the "
           "deadline, not the CPU, then sets that case's tick rate."
           if silent else
           "These are late reports (a worker not scheduled in time on the two loaded cores), "
           "not lost workers."))


def growth(loops: list[LoopResult]) -> str:
    """What one more worker costs, from the smallest and the largest 1-replica case."""
    one = sorted((r for r in loops if r.fusion == 1), key=lambda r: r.workers)
    if len(one) < 2:
        return ""
    a, b = one[0], one[-1]
    slope = (total_cpu(b) - total_cpu(a)) / (b.workers - a.workers)
    fslope = (sum(b.cpu_per_tick["fusion"].values())
              - sum(a.cpu_per_tick["fusion"].values())) / (b.workers - a.workers)
    return (f" Each added worker costs the loop about {us(slope)} of CPU per tick (its own "
            f"process, one more link for z(k), one more report), of which about "
            f"{us(fslope)} fall on the fusion's tick, which is sequential.")


def linger_guard(micro: Micro) -> str:
    if "linger_guard" not in micro:
        return ""
    g = micro["linger_guard"].seconds
    per_s = 1 / GUARD_PERIOD_S
    return (f" Not per tick but per second: the TCP-linger guard (`pac.bus.linger`) scans "
            f"every descriptor of its process {per_s:g} times a second; a pass costs {us(g)} "
            f"with the 68 sockets of a process of the 32-worker mesh, i.e. about "
            f"{100 * 35 * per_s * g / 2:.0f} % of the two cores for the 35 processes of that "
            "loop (in the third column of the CPU table, and holding the GIL meanwhile).")


def why(r: Results) -> str:
    """Why a target is not met (bench/templates/loop_why.md)."""
    if all(r.targets()):
        return "Every target is met on this machine."
    r4, rt = r.r4, r.rt
    cpu_ms = total_cpu(r4) * 1e3
    bound = ("more than two cores give in 1 ms, so 1000 ticks/s is out of reach even on an "
             "idle machine with perfect overlap" if cpu_ms > 2.0 else
             "less than two cores give in 1 ms, but it goes through three hops in sequence")
    return report.render_template(
        "loop_why.md", transport=us(1.5 * r.rtt), budget=us(5 * r.rtt), cpu_ms=f"{cpu_ms:.1f}",
        bound=bound, period=ms(1 / r4.rate), util=f"{100 * total_cpu(r4) * r4.rate / 2.0:.0f}",
        other_load=f"{r4.other_load:.2f}", rt_workers=rt.workers,
        rt_p99=ms(rt.lat["p99"])).rstrip("\n")


def render_section(r: Results) -> str:
    """The section "## Distributed loop" (bench/templates/loop.md)."""
    t = {k: s.seconds for k, s in r.micro.items()}
    by_mode = {x.mode: x for x in r.rtts}
    r4 = r.r4
    one = sorted((x for x in r.loops if x.fusion == 1), key=lambda x: x.workers)
    return report.render_template(
        "loop.md",
        mode=" (--quick sizes: not the numbers to quote)" if r.quick else "",
        machine=report.machine_list(r.info, MACHINE),
        load_start=f"{r.load_start:.2f}", load_end=f"{r.load_end:.2f}",
        elapsed=f"{r.elapsed_s:.0f}", waited=f"{r.waited_s:.0f}",
        quiet_wait=f"{r.cfg.quiet_wait:.0f}", payload=len(probe_payload()),
        round_trips=r.cfg.round_trips, table_rtt=table_rtt(r.rtts), rtt=us(r.rtt),
        table_loops=table_loops([*r.loops, r.rt], r.rtt), table_cpu=table_cpu(r.loops),
        table_steps=table_steps(r.micro), profile_ticks=r.prof_run.ticks,
        profile_rate=f"{r.prof_run.rate:.0f}",
        table_profile=table_profile(r.profiles, r.loops[0]),
        top_functions=top_functions(r.profiles), table_puts=table_puts(r.profiles),
        worker_cpu=us(sum(r4.cpu_per_tick.get("worker", {}).values())),
        fusion_cpu=us(sum(r4.cpu_per_tick.get("fusion", {}).values())),
        plant_cpu=us(sum(r4.cpu_per_tick.get("plant", {}).values())),
        loop_cpu=us(total_cpu(r4)), util=f"{100 * total_cpu(r4) * r4.rate / 2.0:.0f}",
        two_cores=us(2 / r4.rate),
        own_worker=us(t["meas_decode"] + t["step"] + t["report_build"] + t["report_encode"]),
        own_fusion=us(t["meas_decode"] + 4 * t["report_decode"] + t["fuse_4"]
                      + t["fusion_encode_4"]),
        own_plant=us(t["meas_build"] + t["truth_build"] + t["control_decode_4"]),
        bus_rt=us((by_mode["bus"].cpu_ping + by_mode["bus"].cpu_echo) / 2),
        zenoh_rt=us((by_mode["zenoh"].cpu_ping + by_mode["zenoh"].cpu_echo) / 2),
        largest="; ".join(f"{p.name}: " + ", ".join(f"{b} {us(v)}"
                                                    for b, v in list(p.buckets.items())[:2])
                          for p in r.profiles.values()),
        cpu_lines=", ".join(f"N = {x.workers}: {total_cpu(x) * 1e3:.1f} ms" for x in one),
        grow=growth(r.loops), tail_workers=one[-1].workers, tail_rate=f"{one[-1].rate:.0f}",
        guard=linger_guard(r.micro), rt_workers=r.rt.workers, rt_p50=ms(r.rt.lat["p50"]),
        anomaly=anomaly(r), table_targets=table_targets(r), why=why(r))


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--_echo"]:
        return echo_main(argv[1], int(argv[2]), Path(argv[3]))
    if argv[:1] == ["--_profile"]:
        return profile_main(argv[1], argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run (about a minute)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where benchmarks.md and figures/ go (default: the repo's docs/ for a "
                         "full run, a temporary directory with --quick)")
    args = ap.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    out_dir: Path = args.out_dir or (
        Path(tempfile.mkdtemp(prefix="bench_loop_")) if args.quick else report.DOCS)
    started = time.perf_counter()
    load_start = report.load1()
    info = report.machine_info()
    print("machine: " + ", ".join(f"{k}={info[k]}" for k in MACHINE))
    print(f"load average at start: {load_start:.2f} (1 min)")
    work = Path(tempfile.mkdtemp(prefix="bench_loop_work_"))

    waited = wait_quiet(cfg.quiet_wait)
    with baseline.checkout(CONDITION_QUEUE_REV) as tree:
        rtts = [round_trip(mode, cfg.round_trips, tree / "pac" / "bus.py")
                for mode in ("zenoh", "before", "direct", "bus")]
    rtt = next(r for r in rtts if r.mode == "zenoh").p50
    print(f"\n1. zenoh round trip on loopback, {cfg.round_trips} round trips, "
          f"{len(probe_payload())}-byte msgpack payload\n" + table_rtt(rtts))

    loops: list[LoopResult] = []
    for n, f, ticks in cfg.lockstep:
        waited += wait_quiet(cfg.quiet_wait)
        loops.append(run_loop(n, f, ticks, work))
        print(loop_line(loops[-1]), flush=True)
    n_rt, secs = cfg.realtime
    waited += wait_quiet(cfg.quiet_wait)
    rt = run_loop(n_rt, 1, round(secs * 10), work, lockstep=False, speed=1.0)
    print(loop_line(rt), flush=True)
    for r in [*loops, rt]:
        if r.never_fused:
            print(f"  !! {r.workers} workers ({r.mode}): {len(r.never_fused)} workers alive but "
                  f"never fused: {', '.join(r.never_fused)}")
    print("\n2. the loop (pac.deploy.run: every role its own process)\n"
          + table_loops([*loops, rt], rtt))
    print("\nCPU per lockstep tick, total (main thread / zenoh runtime threads / other Python "
          "threads)\n" + table_cpu(loops))

    sizes = tuple(sorted({n for n, _, _ in cfg.lockstep}))
    micro = microbench(cfg.micro_n, sizes, work)
    print("\n3a. steps of a tick, in one process (best of 5)\n" + table_steps(micro))
    prof_dir = work / "profiles"
    prof_dir.mkdir()
    waited += wait_quiet(cfg.quiet_wait)
    with profiled_roles(prof_dir):
        prof_run = run_loop(4, 1, cfg.profile_ticks, work / "profiled", profile=True)
    profiles = read_profiles(prof_dir, prof_run.window_ticks)
    print(f"\n3b. cProfile (wall clock, main thread) of the plant, the fusion and one worker, "
          f"lockstep, 4 workers, {prof_run.ticks} ticks ({prof_run.rate:.0f} ticks/s under "
          f"the profiler)\n" + table_profile(profiles, loops[0]))
    print("\nzenoh put, in the same profiled run\n" + table_puts(profiles))
    print(top_functions(profiles))

    results = Results(cfg=cfg, quick=args.quick, info=info, load_start=load_start,
                      load_end=report.load1(), elapsed_s=time.perf_counter() - started,
                      waited_s=waited, rtts=rtts, loops=loops, rt=rt, micro=micro,
                      prof_run=prof_run, profiles=profiles)
    print("\ntargets:\n" + table_targets(results))

    fig_path = out_dir / "figures" / "loop_scaling.png"
    figure(fig_path, loops, rt, rtt)
    raw = {"rtt": [dataclasses.asdict(r) for r in rtts],
           "loops": [dataclasses.asdict(r) for r in [*loops, rt]],
           "micro": {k: s.seconds for k, s in micro.items()},
           "profile": {name: p.buckets for name, p in profiles.items()},
           "elapsed_s": results.elapsed_s}
    (work / "results.json").write_text(json.dumps(raw, indent=1, default=str))
    report.write_section(out_dir / "benchmarks.md", render_section(results))
    print(f"\nwrote {fig_path} and the '## Distributed loop' section of "
          f"{out_dir / 'benchmarks.md'} ({results.elapsed_s:.0f} s; raw results in "
          f"{work / 'results.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
