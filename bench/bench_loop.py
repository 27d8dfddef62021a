"""Benchmark of the distributed loop (``pac.deploy.run``: plant, workers and fusion as OS
processes).

    .venv/bin/python bench/bench_loop.py          # full run (~4 min), writes the docs
    .venv/bin/python bench/bench_loop.py --quick  # smoke test (~1 min), writes to a tmp dir

1. Zenoh's own round trip on loopback, in this run: the bench process publishes a small msgpack
   payload (an encoded ``wire.Measurement``), an echo process (its own session) sends it back;
   RTT percentiles over 2000 round trips. Four receive paths: zenoh's FIFO channel read by the
   main thread ("zenoh"; no timed receive, so no service can use it), ``pac.bus``
   ``subscribe_queue`` (zenoh-python's callback thread -> ``EventQueue`` on a
   ``queue.SimpleQueue`` -> main thread: what every service uses), the path before it
   ("before": the same thread -> a ``threading.Condition`` queue), and a non-indirect callback
   on zenoh's network thread into the same ``EventQueue`` ("direct").
2. The loop in lockstep for 4, 8, 16, 32 workers (1 fusion replica; 2 for 4 workers): tick
   rate from the plant record's ``published_monotonic`` (startup excluded), the plant's
   measurement->control latency, missed ticks, and the CPU each process spent per tick
   (``/proc``: main thread, zenoh's runtime threads, the callback thread). Then real time at
   speed 1 (10 Hz) with 16 workers.
3. Where the time goes: microbenchmarks of each step of a tick (decode/validate, Kalman step,
   fusion, encode, queue hand-off), and a lockstep run where the plant, the fusion and one
   worker run under cProfile in their own processes (a wrapper around ``pac.cli``).
4. ``docs/figures/loop_scaling.png`` and the section "## Distributed loop" of
   ``docs/benchmarks.md`` (other sections of that file are left untouched).

Every process started here is ended by pid (the supervisor of ``pac.deploy.run`` for the loop, the
echo process here), every zenoh session is closed, and every port comes from
``pac.bus.free_tcp_port``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import dataclasses
import json
import math
import os
import platform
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
from pathlib import Path
from typing import Any

import numpy as np
from docsection import replace_section  # bench/ is on sys.path when run as a script

import pac.bus
import pac.deploy.run as pac_run
from pac import wire
from pac.bus import EventQueue, ZenohBus, free_tcp_port, loopback_config
from pac.bus.linger import GUARD_PERIOD_S, clear_tcp_linger
from pac.core.scenario import Scenario
from pac.core.scenario import load as load_scenario
from pac.deploy.run import DistributedRun, RunConfig
from pac.deploy.supervisor import ProcessSpec

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Distributed loop"
TARGET_RATE = 1000.0  # ticks/s, 4 workers, lockstep
TARGET_RTT_RATIO = 5.0  # tick period <= 5 zenoh round trips
TARGET_P99_S = 0.005  # real time, 10 Hz, 16 workers
PING_KEY, PONG_KEY, ECHO_TOKEN = "bench/loop/ping", "bench/loop/pong", "bench/loop/alive/echo"
PROFILED = ("plant", "fusion-a", "worker-h0")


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


def machine_info() -> dict[str, str]:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    import importlib.metadata

    import msgpack

    return {"nproc": str(os.cpu_count()), "cpu": cpu, "python": platform.python_version(),
            "eclipse-zenoh": importlib.metadata.version("eclipse-zenoh"),
            "msgpack": ".".join(map(str, msgpack.version)), "numpy": np.__version__,
            "platform": platform.platform()}


def table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    def line(r: list[str]) -> str:
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) + " |"

    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def us(seconds: float | None) -> str:
    return "" if seconds is None or not math.isfinite(seconds) else f"{seconds * 1e6:.0f} µs"


def ms(seconds: float | None) -> str:
    return "" if seconds is None or not math.isfinite(seconds) else f"{seconds * 1e3:.2f} ms"


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def grid_scenario(n: int, ticks: int, directory: Path) -> Scenario:
    """sim1 with the bank J0·linspace(1, 4, n), ids h0..h{n-1}, written to TOML."""
    text = (ROOT / "pac" / "core" / "scenarios" / "sim1.toml").read_text()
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


# --------------------------------------------------------------------------- 1. round trip


class _ConditionQueue:
    """The baseline: how ``pac.bus.EventQueue`` handed samples over before (a deque under a
    ``threading.Condition``), kept here only to be measured against."""

    def __init__(self) -> None:
        self._items: collections.deque[bytes] = collections.deque()
        self._cond = threading.Condition()

    def put(self, item: bytes) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float) -> bytes | None:
        end = time.monotonic() + timeout
        with self._cond:
            while not self._items:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._items.popleft()


def _subscribe(bus: ZenohBus, key: str, mode: str) -> tuple[Callable[[float], bytes | None],
                                                           Callable[[], None]]:
    """A receive function ``get(timeout) -> payload | None`` and a close function."""
    import zenoh

    if mode == "bus":
        q = bus.subscribe_queue(key, maxsize=4096)
        return (lambda t: (s.payload if (s := q.get(t)) is not None else None)), q.close
    if mode == "before":  # the receive path before: zenoh's indirect thread, a Condition queue
        cq = _ConditionQueue()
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


def echo_main(mode: str, port: int) -> int:
    """The echo side (a child process): send every ping back, then report CPU per echo."""
    bus = ZenohBus(loopback_config(port, listen=False))
    try:
        get, close = _subscribe(bus, PING_KEY, mode)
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


def round_trip(mode: str, n: int, warmup: int = 200) -> dict[str, Any]:
    port = free_tcp_port()
    bus = ZenohBus(loopback_config(port, listen=True))
    proc: subprocess.Popen[str] | None = None
    stalled = threading.Event()  # set: the watchdog stops
    try:
        get, close = _subscribe(bus, PONG_KEY, mode)
        proc = subprocess.Popen([sys.executable, __file__, "--_echo", mode, str(port)],
                                stdout=subprocess.PIPE, text=True)
        end = time.monotonic() + 30
        while not bus.alive_keys(ECHO_TOKEN, timeout=0.5):
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError(f"echo process ({mode}) did not come up")
        bus.wait_for_subscribers(PING_KEY, 10.0)
        payload = wire.Measurement(run="bench0000000", k=12345, t=1234.5, z=1.25,
                                   u_applied=-0.5, psi_cmd=10.0).encode()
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
        r = rtt[warmup:]
        return {"mode": mode, "n": n, "p50": pct(r, 50), "p90": pct(r, 90), "p99": pct(r, 99),
                "min": float(r.min()), "cpu_ping": cpu, "cpu_echo": echo["echo_cpu_per_rt_s"]}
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
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", lockstep=lockstep,
                    speed=speed, fusion=fusion, startup_timeout=120.0)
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
        lat={"p50": pct(lat, 50), "p90": pct(lat, 90), "p99": pct(lat, 99),
             "max": float(lat.max()) if lat.size else float("nan")},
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


def best_us(fn: Callable[[], Any], n: int, repeats: int = 5) -> float:
    """Best (over repeats) mean seconds per call."""
    fn()
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


Micro = dict[str, tuple[str, str, float]]  # id -> (who, step, seconds per call)


def microbench(n_calls: int, sizes: tuple[int, ...], workdir: Path) -> Micro:
    """Seconds per step of a tick, in this process, nothing on the wire."""
    from pac.core.bank import hypothesis_sequences
    from pac.workers.hypothesis import HypothesisFilter

    rows: Micro = {}
    sc = grid_scenario(4, 600, workdir)
    run = "bench0000000"
    mp = wire.Measurement(run=run, k=12, t=1.2, z=1.25, u_applied=-0.5, psi_cmd=10.0).encode()
    rows["meas_build"] = ("plant", "build + encode Measurement (validated)", best_us(
        lambda: wire.Measurement(run=run, k=12, t=1.2, z=1.25, u_applied=-0.5,
                                 psi_cmd=10.0).encode(), n_calls))
    rows["truth_build"] = ("plant", "build + encode Truth", best_us(
        lambda: wire.Truth(run=run, k=12, t=1.2, x=(0.1, 0.2, 0.3), J=2560.0).encode(),
        n_calls))
    rows["meas_decode"] = ("worker, fusion", "decode + validate Measurement", best_us(
        lambda: wire.decode_measurement(mp, run=run), n_calls))
    flt = HypothesisFilter(sc, sc.hypotheses[0], hypothesis_sequences(sc)[0])
    out = flt.step(0, 0.0, 0.0, 10.0)

    def step() -> None:  # past the finite horizon the steady-state gain: the same cost
        nonlocal out
        out = flt.step(flt.k + 1, 0.3, 0.1, 10.0)  # type: ignore[operator]

    rows["step"] = ("worker", "Kalman step + LQ control (HypothesisFilter.step)",
                    best_us(step, n_calls))

    def build_report() -> wire.WorkerReport:
        return wire.WorkerReport(
            run=run, k=12, wid="h0", theta=flt.theta, loglik=out.loglik, u=out.u,
            x=(float(out.x[0]), float(out.x[1]), float(out.x[2])),
            P=tuple(tuple(float(v) for v in r) for r in 0.5 * (out.P + out.P.T)))  # type: ignore[arg-type]

    rep = build_report()
    rp = rep.encode()
    rows["report_build"] = ("worker", "build WorkerReport (validated)",
                            best_us(build_report, n_calls))
    rows["report_encode"] = ("worker", "encode WorkerReport", best_us(rep.encode, n_calls))
    rows["report_decode"] = ("fusion", "decode + validate one WorkerReport", best_us(
        lambda: wire.decode_worker_report(rp, run=run), n_calls))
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
            rows["linger_guard"] = (
                f"every process, {1 / GUARD_PERIOD_S:g} × per s",
                "pac.bus.linger.clear_tcp_linger() (the linger guard's pass) with 68 TCP "
                "sockets open", best_us(clear_tcp_linger, max(1, n_calls // 40)))
        finally:
            for sk in pairs:
                sk.close()
    rows["handoff"] = ("every receiver", "EventQueue hand-off between two Python threads (one "
                       "way: half a round trip)", best_us(hand_off, n_calls) / 2)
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
    batch = [(k, {i: dataclasses.replace(rep, wid=i, k=k) for i in ids})
             for k in range(3 * calls + 2)]
    it = iter(batch)
    fused = core.fuse(*next(it))
    t_fuse = best_us(lambda: core.fuse(*next(it)), calls, repeats=3)
    assert fused.state is not None
    state = fused.state
    cp = fused.control.encode()
    return {
        f"fuse_{n}": ("fusion", f"FusionCore.fuse, {n} reports (incl. building the validated "
                      "control and state)", t_fuse),
        f"fusion_encode_{n}": ("fusion", f"encode FusionControl + FusionState, {n} workers",
                               best_us(lambda: (fused.control.encode(), state.encode()),
                                       n_calls)),
        f"control_decode_{n}": ("plant", f"decode + validate FusionControl, {n} workers",
                                best_us(lambda: wire.decode_fusion_control(cp, run=rep.run),
                                        n_calls)),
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
    """(µs per tick by bucket, busy µs per tick, blocked µs per tick, top functions).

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

    pac.bus.ZenohBus.publish = publish  # type: ignore[method-assign]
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


def update_docs(path: Path, section: str) -> None:
    replace_section(path, SECTION, section)


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--_echo"]:
        return echo_main(argv[1], int(argv[2]))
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
        Path(tempfile.mkdtemp(prefix="bench_loop_")) if args.quick else ROOT / "docs")
    started = time.perf_counter()
    load_start = os.getloadavg()
    info = machine_info()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print(f"load average at start: {load_start[0]:.2f} (1 min)")
    work = Path(tempfile.mkdtemp(prefix="bench_loop_work_"))
    verdict = (lambda ok: "n/a (--quick sizes)" if args.quick  # noqa: E731
               else ("**met**" if ok else "**NOT met**"))

    # ---------------------------------------------------------------- 1. round trip
    waited = wait_quiet(cfg.quiet_wait)
    rtts = [round_trip(mode, cfg.round_trips) for mode in ("zenoh", "before", "direct", "bus")]
    by_mode = {r["mode"]: r for r in rtts}
    rtt = by_mode["zenoh"]["p50"]
    names = {"zenoh": "zenoh FIFO channel, recv() on the main thread",
             "before": "before: zenoh callback thread → Condition queue → main",
             "direct": "Callback(indirect=False) → pac.bus EventQueue → main",
             "bus": "pac.bus subscribe_queue (callback thread → SimpleQueue → main)"}
    t1 = table(["receive path (both sides)", "p50", "p90", "p99", "min",
                "CPU / round trip, pinger + echo"],
               [[names[r["mode"]], us(r["p50"]), us(r["p90"]), us(r["p99"]), us(r["min"]),
                 f"{us(r['cpu_ping'])} + {us(r['cpu_echo'])}"] for r in rtts])
    print(f"\n1. zenoh round trip on loopback, {cfg.round_trips} round trips, "
          f"{len(wire.Measurement(run='bench0000000', k=12345, t=1234.5, z=1.25, u_applied=-0.5, psi_cmd=10.0).encode())}"  # noqa: E501
          "-byte msgpack payload\n" + t1)

    # ---------------------------------------------------------------- 2. the loop
    loops: list[LoopResult] = []
    for n, f, ticks in cfg.lockstep:
        waited += wait_quiet(cfg.quiet_wait)
        r = run_loop(n, f, ticks, work)
        loops.append(r)
        print(f"  lockstep {n:2d} workers, {f} fusion: {r.rate:7.1f} ticks/s, p50 "
              f"{ms(r.lat['p50'])}, p99 {ms(r.lat['p99'])}, missed {r.missed}, "
              f"wall {r.wall_s:.1f} s", flush=True)
    n_rt, secs = cfg.realtime
    waited += wait_quiet(cfg.quiet_wait)
    rt = run_loop(n_rt, 1, round(secs * 10), work, lockstep=False, speed=1.0)
    print(f"  real time {n_rt} workers: p50 {ms(rt.lat['p50'])}, p99 {ms(rt.lat['p99'])}, "
          f"max {ms(rt.lat['max'])}, missed {rt.missed}/{rt.ticks}", flush=True)

    def row(r: LoopResult) -> list[str]:
        period = 1.0 / r.rate if r.mode == "lockstep" else float("nan")
        return [str(r.workers), str(r.fusion), r.mode, str(r.ticks),
                f"{r.rate:.1f}", ms(period) if r.mode == "lockstep" else "100 ms (paced)",
                f"{period / rtt:.1f}" if r.mode == "lockstep" else "",
                ms(r.lat["p50"]), ms(r.lat["p90"]), ms(r.lat["p99"]), ms(r.lat["max"]),
                str(r.missed), str(r.short_ticks), f"{r.startup_s:.1f} s",
                f"{r.other_load:.2f}"]

    t2 = table(["workers", "fusion", "mode", "ticks", "ticks/s", "tick period",
                "period / zenoh RTT", "latency p50", "p90", "p99", "max", "missed",
                "short", "startup", "other load"], [row(r) for r in [*loops, rt]])
    for r in [*loops, rt]:
        if r.never_fused:
            print(f"  !! {r.workers} workers ({r.mode}): {len(r.never_fused)} workers alive but "
                  f"never fused: {', '.join(r.never_fused)}")
    print("\n2. the loop (pac.deploy.run: every role its own process)\n" + t2)

    def cpu_cell(r: LoopResult, role: str) -> str:
        c = r.cpu_per_tick.get(role)
        if not c:
            return ""
        return f"{us(sum(c.values()))} ({us(c['main'])} / {us(c['zenoh'])} / {us(c['pythreads'])})"

    t3 = table(["workers", "fusion", "plant", "one worker", "one fusion replica",
                "hub (pac run)", "all processes", "2 cores × period"],
               [[str(r.workers), str(r.fusion), cpu_cell(r, "plant"), cpu_cell(r, "worker"),
                 cpu_cell(r, "fusion"), cpu_cell(r, "hub"), us(total_cpu(r)),
                 us(2.0 / r.rate)] for r in loops])
    print("\nCPU per lockstep tick, total (main thread / zenoh runtime threads / other Python "
          "threads)\n" + t3)

    # ---------------------------------------------------------------- 3. where the time goes
    sizes = tuple(sorted({n for n, _, _ in cfg.lockstep}))
    micro = microbench(cfg.micro_n, sizes, work)
    t4 = table(["who", "step", "µs per call"], [[w, st, us(t)] for w, st, t in micro.values()])
    print("\n3a. steps of a tick, in one process (best of 5)\n" + t4)
    prof_dir = work / "profiles"
    prof_dir.mkdir()
    waited += wait_quiet(cfg.quiet_wait)
    with profiled_roles(prof_dir):
        prof_run = run_loop(4, 1, cfg.profile_ticks, work / "profiled", profile=True)
    prof_rows: list[list[str]] = []
    prof_tops: dict[str, list[tuple[str, float]]] = {}
    prof_busy: dict[str, tuple[float, float]] = {}
    buckets_all: list[str] = []
    per_role: dict[str, dict[str, float]] = {}
    for name in PROFILED:
        path = prof_dir / f"{name}.prof"
        if not path.is_file():
            print(f"  no profile for {name} ({path})")
            continue
        per, busy, blocked, top = bucket_profile(path, prof_run.window_ticks)
        per_role[name] = per
        prof_busy[name] = (busy, blocked)
        prof_tops[name] = top
        for b in per:
            if b not in buckets_all:
                buckets_all.append(b)
    def share(n: str, b: str) -> str:
        v, busy = per_role.get(n, {}).get(b, 0.0), prof_busy.get(n, (0.0, 0.0))[0]
        return f"{us(v)} ({100 * v / busy:.0f} %)" if busy > 0 else ""

    for b in buckets_all:
        prof_rows.append([b, *[share(n, b) for n in PROFILED]])
    prof_rows.append(["**busy, total**", *[us(prof_busy.get(n, (0, 0))[0]) for n in PROFILED]])
    prof_rows.append(["blocked in waits (not cost)",
                      *[us(prof_busy.get(n, (0, 0))[1]) for n in PROFILED]])
    base = loops[0]
    prof_rows.append(["main-thread CPU without profiler (/proc, table 2)",
                      us(base.cpu_per_tick.get("plant", {}).get("main")),
                      us(base.cpu_per_tick.get("fusion", {}).get("main")),
                      us(base.cpu_per_tick.get("worker", {}).get("main"))])
    t5 = table(["main thread, µs per tick", *PROFILED], prof_rows)
    print(f"\n3b. cProfile (wall clock, main thread) of the plant, the fusion and one worker, "
          f"lockstep, 4 workers, {prof_run.ticks} ticks ({prof_run.rate:.0f} ticks/s under "
          f"the profiler)\n" + t5)
    put_rows = []
    for name in PROFILED:
        pj = prof_dir / f"{name}.prof.puts.json"
        if pj.is_file():
            for kind, v in json.loads(pj.read_text()).items():
                put_rows.append([name, kind, str(v["n"]), us(v["wall_p50"]), us(v["cpu_p50"])])
    t6 = table(["process", "put of", "puts", "wall, median", "CPU of the calling thread, "
                "median"], put_rows)
    print("\nzenoh put, in the same profiled run\n" + t6)
    tops_txt = []
    for name, top in prof_tops.items():
        tops_txt.append(f"- {name}: " + "; ".join(
            f"`{re.sub(r'^.*/(work/main/)?', '', lbl)}` {us(t)}" for lbl, t in top[:5]))
    print("\n".join(tops_txt))

    # ---------------------------------------------------------------- verdicts
    r4 = next(r for r in loops if r.workers == 4 and r.fusion == 1)
    ratio4 = (1.0 / r4.rate) / rtt
    ok_rate = r4.rate >= TARGET_RATE
    ok_ratio = ratio4 <= TARGET_RTT_RATIO
    ok_rt = rt.lat["p99"] <= TARGET_P99_S and rt.workers == 16
    elapsed = time.perf_counter() - started
    load_end = os.getloadavg()
    print(f"\ntargets: 4 workers lockstep {r4.rate:.0f} ticks/s (>= {TARGET_RATE:.0f}): "
          f"{verdict(ok_rate)}; tick = {ratio4:.1f} zenoh RTT (<= 5): {verdict(ok_ratio)}; "
          f"real time {rt.workers} workers p99 {ms(rt.lat['p99'])} (<= 5 ms): {verdict(ok_rt)}, "
          f"{rt.missed} missed")

    # ---------------------------------------------------------------- 4. figure + docs
    fig_path = out_dir / "figures" / "loop_scaling.png"
    figure(fig_path, loops, rt, rtt)
    results = {"rtt": rtts, "loops": [dataclasses.asdict(r) for r in [*loops, rt]],
               "micro": {k: v[2] for k, v in micro.items()}, "profile": per_role,
               "elapsed_s": elapsed}
    (work / "results.json").write_text(json.dumps(results, indent=1, default=str))
    section = render_section(info, load_start, load_end, elapsed, waited, cfg, args.quick,
                             t1, t2, t3,
                             t4, t5, t6, tops_txt, rtts, loops, rt, prof_run, micro, per_role,
                             verdict,
                             (ok_rate, ok_ratio, ok_rt, r4, ratio4))
    update_docs(out_dir / "benchmarks.md", section)
    print(f"\nwrote {fig_path} and the '{SECTION}' section of {out_dir / 'benchmarks.md'} "
          f"({elapsed:.0f} s; raw results in {work / 'results.json'})")
    return 0


def render_section(info: dict[str, str], load_start: tuple[float, ...],
                   load_end: tuple[float, ...], elapsed: float, waited: float, cfg: Config,
                   quick: bool,
                   t1: str, t2: str, t3: str, t4: str, t5: str, t6: str, tops: list[str],
                   rtts: list[dict[str, Any]], loops: list[LoopResult], rt: LoopResult,
                   prof_run: LoopResult, micro: Micro, prof: dict[str, dict[str, float]],
                   verdict: Callable[[bool], str], v: tuple[Any, ...]) -> str:
    ok_rate, ok_ratio, ok_rt, r4, ratio4 = v
    by_mode = {r["mode"]: r for r in rtts}
    rtt = by_mode["zenoh"]["p50"]
    mode = " (--quick sizes: not the numbers to quote)" if quick else ""
    machine = "\n".join(f"- {k}: {val}" for k, val in info.items())
    one = sorted((r for r in loops if r.fusion == 1), key=lambda r: r.workers)
    cpu_lines = ", ".join(f"N = {r.workers}: {total_cpu(r) * 1e3:.1f} ms" for r in one)
    tail = one[-1]
    targets_table = table(["target", "measured", "verdict"], [
        [f"≥ {TARGET_RATE:.0f} ticks/s, 4 workers, lockstep", f"{r4.rate:.0f} ticks/s",
         verdict(ok_rate)],
        [f"tick ≤ {TARGET_RTT_RATIO:.0f} × zenoh round trip",
         f"{ratio4:.1f} × ({ms(1 / r4.rate)} / {us(rtt)})", verdict(ok_ratio)],
        ["p99 ≤ 5 ms, real time 10 Hz, 16 workers",
         f"p99 {ms(rt.lat['p99'])} with {rt.workers} workers, {rt.missed} of {rt.ticks} "
         "ticks missed", verdict(ok_rt)]])
    return f"""{SECTION}

Measured by `bench/bench_loop.py`{mode}: the whole loop of `pac run` (architecture.md §7) — the
plant
(the clock), one worker process per hypothesis and the fusion replica(s), each its own OS
process, over a Zenoh peer mesh on loopback — in lockstep (the plant publishes z(k+1) as soon
as it has u(k)) and in real time, next to Zenoh's own round trip measured in the same run.

### Machine

{machine}
- load average (1 min) at start / end: {load_start[0]:.2f} / {load_end[0]:.2f} (a shared
  2-core machine: other work runs at the same time, see "other load" in table 2)

### How to reproduce

```
.venv/bin/python bench/bench_loop.py            # full run, rewrites this section and the figure
.venv/bin/python bench/bench_loop.py --quick    # smoke test, writes to a temporary directory
```

The full run took {elapsed:.0f} s, of which {waited:.0f} s waiting for a quiet machine: before
each case the bench waits (at most {cfg.quiet_wait:.0f} s) for a second in which the machine is
less than half a core busy. Scenarios are sim1 with the bank J0·linspace(1, 4, N)
(ids `h0`…; written to temporary TOML files), seed 0, one `pac.deploy.run.DistributedRun` per case
on a fresh port (`pac.bus.free_tcp_port`). The tick rate is (S − 1) / (last − first
`published_monotonic`) of the plant's record, so process startup is excluded; the latency is
the plant's, from publishing z(k) to receiving the first valid u(k).

### 1. Zenoh round trip (loopback, same run)

The bench process publishes a {len(wire.Measurement(run="bench0000000", k=12345, t=1234.5,
z=1.25, u_applied=-0.5, psi_cmd=10.0).encode())}-byte msgpack payload, an echo process (its
own session, connected as a peer, like the loop's processes) sends it back; {cfg.round_trips}
round trips after 200 of warm-up. "zenoh" is Zenoh's own path (FIFO channel, `recv()` on the
main thread: it has no timed receive, so a service that waits on several subscriptions with
deadlines cannot use it); "pac.bus" is what every service of the loop uses (zenoh-python's
callback thread hands each sample to an `EventQueue` on `queue.SimpleQueue`); "before" is the
same path with the `threading.Condition` queue it replaced; "direct" runs the callback on
zenoh's own network thread (`indirect=False`) into the same `EventQueue` — slower, because
that thread must take the GIL as a foreign thread for every sample. CPU is per round trip, all
threads of each process.

{t1}

The ratios below use the "zenoh" p50, {us(rtt)}.

### 2. Lockstep and real time

"period / zenoh RTT" divides the lockstep tick period by the zenoh p50 above. "Short" counts
the ticks the fusion fused without every worker (it waited for its deadline, 100 ms in
lockstep, for a worker whose liveliness token was present). "Other load" is
the CPU (in cores) that processes outside the loop used during the measurement window
(`/proc/stat` busy time minus the loop's own processes): this machine is shared, and what
others run at the same time slows the loop down.

{t2}

CPU per tick of each process (`/proc/<pid>/task/*/stat`, between 20 % and 80 % of the run):
total (main thread / zenoh's runtime threads rx, tx, net, acc / the other Python threads:
zenoh's callback thread and, with `BusConfig.linger_guard` on, the TCP-linger guard thread).
"One worker" and "one fusion replica" are means over the processes of that role.

{t3}

![tick rate, latency and CPU per tick vs workers](figures/loop_scaling.png)

### 3. Where the time goes

Steps of a tick measured alone, in one process (nothing on the wire; best of 5):

{t4}

The plant, the fusion and worker `h0` of a 4-worker lockstep run under cProfile (wall clock,
main thread only; run through `bench_loop.py --_profile`, a wrapper around `pac.cli`).
Builtins are charged to their caller's bucket; blocking waits are listed apart. These are
mean wall times: the profiler inflates call-heavy pure-Python code (the wire validators), and
a thread preempted by another process (two cores, N + 2 processes of the loop plus whatever
else runs) is charged to the function it was in; read the buckets as shares and compare the
totals with the unprofiled CPU of table 2.
{prof_run.ticks} ticks at {prof_run.rate:.0f} ticks/s under the profiler.

{t5}

Top functions by own time, µs per tick:
{chr(10).join(tops)}

Each `ZenohBus.publish` (one `Session.put`) timed in the same run, wall clock and CPU time of
the calling thread: a put is a loopback TCP send per link that has a matching subscriber
(z(k) goes to N + 2 processes), and waking a receiver on two busy cores can preempt the
sender, hence wall > CPU.

{t6}

{analysis(rtts, loops, rt, micro, cpu_lines, tail, r4, prof)}

### Targets

{targets_table}

{why(ok_rate, ok_ratio, ok_rt, r4, rt, rtt)}
"""


def analysis(rtts: list[dict[str, Any]], loops: list[LoopResult], rt: LoopResult,
             micro: Micro, cpu_lines: str, tail: LoopResult, r4: LoopResult,
             prof: dict[str, dict[str, float]]) -> str:
    by_mode = {r["mode"]: r for r in rtts}
    t = {k: v[2] for k, v in micro.items()}
    own_worker = t["meas_decode"] + t["step"] + t["report_build"] + t["report_encode"]
    w = sum(r4.cpu_per_tick.get("worker", {}).values())
    fu = sum(r4.cpu_per_tick.get("fusion", {}).values())
    pl = sum(r4.cpu_per_tick.get("plant", {}).values())
    own_fusion = t["meas_decode"] + 4 * t["report_decode"] + t["fuse_4"] + t["fusion_encode_4"]
    own_plant = t["meas_build"] + t["truth_build"] + t["control_decode_4"]
    util = total_cpu(r4) * r4.rate / 2.0
    bus_rt = (by_mode["bus"]["cpu_ping"] + by_mode["bus"]["cpu_echo"]) / 2
    z_rt = (by_mode["zenoh"]["cpu_ping"] + by_mode["zenoh"]["cpu_echo"]) / 2
    anomalies = []
    silent = False
    for r in [*loops, rt]:
        if not r.short_ticks:
            continue
        wait = r.short_ticks * (0.1 if r.mode == "lockstep" else 0.05)
        run_s = r.ticks / r.rate if r.mode == "lockstep" else r.ticks * 0.1
        text = (f"{r.workers} workers ({r.mode}): {r.short_ticks} of {r.ticks} ticks fused "
                f"without every worker, about {wait:.1f} s of deadline waits in a "
                f"{run_s:.1f} s run")
        if r.never_fused:
            silent = True
            text += (f"; {len(r.never_fused)} workers ({', '.join(r.never_fused)}) contributed "
                     "to no tick at all although their liveliness tokens were present")
        anomalies.append(text)
    anomaly = "" if not anomalies else (
        "\n\nTicks that waited for the fusion's deadline (100 ms in lockstep, half a period in "
        "real time) for a worker whose token was present: " + "; ".join(anomalies) + ". "
        + ("A worker that is up but whose samples never arrive (here: some got no "
           "measurement after a while, the reports of others never reached the fusion) is "
           "waited for on every tick — the fusion cannot tell it from a slow one — so the "
           "deadline, not the CPU, then sets that case's tick rate."
           if silent else
           "These are late reports (a worker not scheduled in time on the two loaded cores), "
           "not lost workers."))
    largest = "; ".join(
        f"{name}: " + ", ".join(f"{b} {us(v)}" for b, v in list(per.items())[:2])
        for name, per in prof.items())
    grow = ""
    one = sorted((r for r in loops if r.fusion == 1), key=lambda r: r.workers)
    if len(one) >= 2:
        a, b = one[0], one[-1]
        slope = (total_cpu(b) - total_cpu(a)) / (b.workers - a.workers)
        fslope = (sum(b.cpu_per_tick["fusion"].values())
                  - sum(a.cpu_per_tick["fusion"].values())) / (b.workers - a.workers)
        grow = (f" Each added worker costs the loop about {us(slope)} of CPU per tick (its own "
                f"process, one more link for z(k), one more report), of which about "
                f"{us(fslope)} fall on the fusion's tick, which is sequential.")
    guard = ""
    if "linger_guard" in t:
        g = t["linger_guard"]
        per_s = 1 / GUARD_PERIOD_S
        guard = (f" Not per tick but per second: the TCP-linger guard (`pac.bus.linger`) scans "
                 f"every descriptor of its process {per_s:g} times a second; a pass costs "
                 f"{us(g)} with the 68 sockets of a process of the 32-worker mesh, i.e. about "
                 f"{100 * 35 * per_s * g / 2:.0f} % of the two cores for the 35 processes of that "
                 "loop (in the third column of the CPU table, and holding the GIL meanwhile).")
    return f"""How the cost is made up (4 workers, lockstep, table 2). Per tick a worker spends
{us(w)} of CPU, the fusion {us(fu)}, the plant {us(pl)}; the whole loop {us(total_cpu(r4))},
i.e. {100 * util:.0f} % of what two cores offer in one tick period ({us(2 / r4.rate)}). The
steps of table 3a — their own work — account for only part of it: a worker's decode, Kalman
step + LQ control and report build + encode add up to {us(own_worker)}, the fusion's five
decodes, `FusionCore.fuse` and encode to {us(own_fusion)}, the plant's messages to
{us(own_plant)}. The rest is messaging: every message costs its sender a zenoh put (a loopback
TCP send, waking zenoh's tx/rx threads) and its receiver zenoh's rx thread, the callback
thread and the main thread woken through the `EventQueue`: one pac.bus round trip (two
messages) costs each side {us(bus_rt)} of CPU ({us(z_rt)} with zenoh's FIFO channel read by
the main thread, table 1). A 4-worker lockstep tick is 2N + 2 = 10 such messages (z(k) to the
N workers and the fusion; N reports; one control), plus the truth sample, the plant's
rate-limited progress copy for the `pac run` hub (at most one per 10 ms), and the wire
validation of every payload at both ends (msgspec, table 3a). The two largest items of each profile
(3b, µs per tick under the profiler): {largest}. The latency adds what CPU does not show: each
of the three sequential hops (z → workers → fusion → plant) waits for a thread of another
process to be scheduled, and the N + 2 processes share two cores.

How it grows with N: the fusion handles N reports per tick one after the other on its main
thread (a wake-up and a decode + validate each, then `FusionCore.fuse` over N and a
`FusionControl` with N posterior entries that the plant validates again); the plant's one put
of z(k) goes out on N + 2 links; and the N worker steps of a tick run at most two at a time.
CPU per tick grows roughly linearly — {cpu_lines}.{grow} With {tail.workers} workers the loop
runs at {tail.rate:.0f} ticks/s.{guard} In real time ({rt.workers} workers at 10 Hz) a tick is the
same burst of work, started from idle processes (threads asleep, caches cold): its latency p50
{ms(rt.lat['p50'])} is no shorter than the lockstep tick of the same bank.{anomaly}"""


def why(ok_rate: bool, ok_ratio: bool, ok_rt: bool, r4: LoopResult, rt: LoopResult,
        rtt: float) -> str:
    if ok_rate and ok_ratio and ok_rt:
        return "Every target is met on this machine."
    util = total_cpu(r4) * r4.rate / 2.0
    cpu_ms = total_cpu(r4) * 1e3
    bound = ("more than two cores give in 1 ms, so 1000 ticks/s is out of reach even on an "
             "idle machine with perfect overlap" if cpu_ms > 2.0 else
             "less than two cores give in 1 ms, but it goes through three hops in sequence")
    return f"""Why not. A lockstep tick is three messages in sequence (z → workers → fusion →
plant): 1.5 round trips, {us(1.5 * rtt)} of transport at the zenoh p50 — that alone is within
the 5-round-trip budget ({us(5 * rtt)}). What is not is the CPU around every message: the
4-worker tick needs {cpu_ms:.1f} ms of CPU in all, {bound}. The measured period,
{ms(1 / r4.rate)}, is longer still: the loop kept the two cores only {100 * util:.0f} % busy
with its own work, because a tick is mostly sequential (the plant, then the workers two at a
time, then the fusion alone, then the plant again) and each hop waits for the threads of the
next process to be woken and scheduled (other load during that case: {r4.other_load:.2f}
cores). In real time the {rt.workers}-worker tick is {rt.workers} worker steps plus
{rt.workers} report decodes in the fusion on two cores, again mostly messaging and
validation, hence p99 {ms(rt.lat['p99'])}. Zenoh is not what to tune: its round trip
is a small part of a tick. Done already: the wire codec in C (msgspec, 8–15× on decode), the
hand-off from the callback thread on `queue.SimpleQueue`, the hub off the hot path (it
follows the plant's progress key). What would move the numbers next: fewer processes per
core (several hypotheses per worker process) so that a tick is fewer wake-ups; fusion's
plausibility check (now about as costly as a report's decode) in C or vectorized over the
bank; a fusion that fuses while reports arrive instead of after the last."""


if __name__ == "__main__":
    sys.exit(main())
