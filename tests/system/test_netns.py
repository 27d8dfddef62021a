"""The distributed loop across three hosts — network namespaces on one machine
(docs/architecture.md §7
"Faults": network partition; "Across machines": deploy/examples/netns.toml).

One deployment for the module: namespaces plant (10.231.0.1: the hub, plant, fusion a), west
(10.231.0.2: workers j1 j2, fusion b) and east (10.231.0.3: workers j3 j4) on a bridge in a
namespace of their own (tests/netns.py), each running ``pac launch <manifest> --host <name>``
with the reference layout, on explicit links (pac.deploy.manifest: the plant and each replica
listen on a port of their own, every worker dials them and the hub, gossip off). The manifest
is the example's hosts with a test [scenario]: real time at speed 1 (dt = 0.1 s: 10 ticks/s;
the plant waits 0.9 dt = 90 ms for u(k)) and a fusion deadline of 30 ms, below the 40 ms delay
of the delay test so that a delayed report is late by construction, not by chance. Each test
runs its own passive observer, a client of the hub, in the plant's namespace (tests/netns.py
``observe``: an MCAP recording rebuilt with pac.observe.recording.recording_to_arrays at the
end, and a live event stream for bounded waits) and also reads the plant's own log (its
missed-tick warnings).

References: docs/architecture.md §7 (a cut-off host rejoins within about 2 s with lease 2 s and
reconnect back-off 100 ms..1 s, pac.bus.BusConfig; a stopped or cut-off worker is excluded by
fusion's deadline; no control tick is missed; every live worker is in every applied control,
and a rejoined one from the tick it is back: docs/protocol.md §7, "A worker's links after a
cut"). Before that test, a lockstep run of a 64-worker bank on the same three hosts (its own
manifest and ports, in the security profile) is compared with the in-process engine. The
measured numbers are printed (``-s``), written to ``<pytest basetemp>/netns_results.json``
(and to ``$PAC_NETNS_RESULTS`` if set) and recorded in docs/multihost.md.

Needs root and ``ip netns`` (iproute2); skipped with the reason otherwise, except where
``CI`` or ``PAC_REQUIRE_NETNS=1`` is set: there a missing prerequisite fails the module. Where
the kernel has no ``sch_netem`` (this project's CI VM), the 100 % loss cut uses ``tc qdisc
pfifo limit 0`` and delay/loss use the userspace emulator of tests/netns.py; the results say
which mechanism ran.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import netns  # tests/netns.py
import numpy as np
import pytest

import pac
from pac.core import scenario as scenario_mod
from pac.deploy import manifest as manifest_mod
from pac.engine.simulate import simulate
from pac.observe.recording import recording_to_arrays

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bench_bank import grid_scenario

pytestmark = [pytest.mark.netns, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "deploy" / "examples" / "netns.toml"
#: The reference layout's contract (docs/architecture.md §7 "Across machines").
LAYOUT = {"plant": ("10.231.0.1", True, ("a",), ()),
          "west": ("10.231.0.2", False, ("b",), ("j1", "j2")),
          "east": ("10.231.0.3", False, (), ("j3", "j4"))}
WORKERS = ("j1", "j2", "j3", "j4")
EAST = ("j3", "j4")
PORT = 7447

SPEED = 1.0  # 10 ticks/s
DT = 0.1
FUSION_DEADLINE = 0.030  # s; the plant's own deadline is 0.9 dt / SPEED = 90 ms
PLANT_DEADLINE = 0.9 * DT / SPEED
DURATION = 600.0  # longer than the module: the plant stays inside the scenario
DELAY_MS = 40.0
LOSS_PCT = 30.0

STARTUP_TIMEOUT = 60.0  # the first tick, on a loaded 2-core machine (10 Python processes)
LEASE_TIMEOUT = 10.0  # the lease is 2 s
REJOIN_TIMEOUT = 20.0
HOLD_TICKS = 30  # a cut lasts the lease plus 3 s
#: The 64-worker lockstep run: an 8 x 8 grid (bench/bench_bank.py), half the bank on west with
#: fusion b, half on east, on ports of its own (its hub 7547) beside the real-time deployment.
BANK = 64
BANK_TICKS = 20
BANK_PORT = 7547
BANK_STARTUP_S = 120.0  # the plant's readiness wait: 70 processes start on 2 shared cores
BANK_TIMEOUT = 300.0  # bound on the whole run [s]
RESULTS: dict[str, Any] = {}
_IDLE = threading.Event()  # never set: a bounded pause between polls of a file


def _strict() -> bool:
    return bool(os.environ.get("CI")) or os.environ.get("PAC_REQUIRE_NETNS") == "1"


# --------------------------------------------------------------------------- deployment


@dataclass
class Launch:
    """``ip netns exec <ns> pac launch MANIFEST --host NAME``: pid, logs, descendants."""

    host: str
    popen: subprocess.Popen[bytes]
    log_dir: Path
    seen: dict[int, int | None] = field(default_factory=dict)  # descendants ever seen

    @property
    def pid(self) -> int:
        return self.popen.pid

    def snapshot(self) -> None:
        self.seen.update(netns.descendants(self.pid))


@dataclass
class Deployment:
    bed: netns.Testbed
    manifest: Path
    run_id: str
    launches: dict[str, Launch]
    tmp: Path
    scenario: scenario_mod.Scenario

    def plant_log(self) -> str:
        path = self.launches["plant"].log_dir / "plant.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def plant_missed(self) -> int:
        """Ticks the plant itself reported missed (its warning per tick with no control)."""
        return self.plant_log().count("no control by the deadline")

    def observe(self, name: str) -> Watch:
        """Start a passive observer in the plant's namespace, a client of the hub (the plant
        host's endpoint); it is live once it answers."""
        plant = self.bed.host("plant")
        jsonl, mcap = self.tmp / f"{name}.jsonl", self.tmp / f"{name}.mcap"
        ep = f"tcp/{plant.address}:{PORT}"
        with open(self.tmp / f"{name}.observer.log", "ab") as log:
            popen = subprocess.Popen(
                plant.exec_argv([sys.executable, str(netns.HERE), "observe", "--connect", ep,
                                 "--jsonl", str(jsonl), "--mcap", str(mcap)]),
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        watch = Watch(netns.Events(jsonl), popen, mcap, self)
        watch.ev.wait(lambda: watch.ev.started is not None or popen.poll() is not None,
                      30.0, "the observer to start")
        assert popen.poll() is None, f"observer exited {popen.returncode}: see {log.name}"
        for launch in self.launches.values():
            launch.snapshot()
        return watch


@dataclass
class Watch:
    """One test's observer: live events, then the recording's arrays."""

    ev: netns.Events
    popen: subprocess.Popen[bytes]
    mcap: Path
    dep: Deployment

    def stop(self) -> int | None:
        if self.popen.poll() is None:
            netns.end_process(self.popen.pid, self.popen, timeout=15.0)
        return self.popen.returncode

    def arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Stop, then the runs.npz arrays of the recording (pac.observe.recording)."""
        assert self.stop() == 0, f"observer exit status {self.popen.returncode}"
        return recording_to_arrays(self.mcap, self.dep.scenario, run=self.dep.run_id)

    # -- conditions on the live stream ----------------------------------------------------
    def healthy(self, ticks: int = 10) -> bool:
        """The last ``ticks`` applied controls all had every worker alive, and are recent."""
        last = self.ev.last_tick
        if last is None or time.monotonic() - self.ev.m[last][0] > 1.0:
            return False
        applied = self.ev.applied()
        ks = range(last - ticks, last)
        return all(k in self.ev.m and k in applied and set(applied[k]["alive"]) == set(WORKERS)
                   for k in ks)

    def wait_healthy(self, timeout: float = 30.0) -> float:
        self.ev.wait(self.healthy, timeout, "the loop with all four workers")
        return time.monotonic()

    def wait_ticks(self, n: int, after: float, what: str) -> int:
        """Wait until ``n`` ticks were published after monotonic time ``after``."""
        k0 = self.ev.tick_at(after)
        assert k0 is not None
        self.ev.wait(lambda: (self.ev.last_tick or -1) >= k0 + n, n * DT / SPEED * 3 + 10.0,
                     f"{n} ticks {what}")
        return k0 + n


def _write_manifest(path: Path, run_id: str) -> None:
    """The example's hosts, verbatim, with a test [scenario]."""
    example = manifest_mod.load(EXAMPLE)
    lines = ["[scenario]", f'name = "{example.scenario.name}"', f'run = "{run_id}"',
             f"seed = {example.scenario.seed}", f'vehicle = "{example.scenario.vehicle}"',
             'mode = "realtime"', f"speed = {SPEED!r}", f"deadline = {FUSION_DEADLINE!r}",
             f"duration = {DURATION!r}", ""]
    for h in example.hosts:
        lines += [f"[hosts.{h.name}]", f'address = "{h.address}"', f'listen = "{h.listen}"',
                  f"plant = {'true' if h.plant else 'false'}",
                  "fusion = [" + ", ".join(f'"{f}"' for f in h.fusion) + "]",
                  "workers = [" + ", ".join(f'"{w}"' for w in h.workers) + "]", ""]
    path.write_text("\n".join(lines))


def _check_layout(m: manifest_mod.Manifest) -> None:
    got = {h.name: (h.address, h.plant, h.fusion, h.workers) for h in m.hosts}
    assert got == LAYOUT, f"{EXAMPLE}: the reference layout changed: {got}"
    assert all(h.listen.port == PORT for h in m.hosts)


@pytest.fixture(scope="module")
def bed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[netns.Testbed]:
    reason = netns.unavailable()
    if reason is not None:
        if _strict():
            pytest.fail(f"multi-host tests must run here (CI/PAC_REQUIRE_NETNS) but: {reason}")
        pytest.skip(reason)
    hosts = {name: addr for name, (addr, *_) in LAYOUT.items()}
    workdir = tmp_path_factory.mktemp("netns")
    testbed = netns.Testbed(hosts, f"pac-{os.getpid()}", workdir)
    with testbed:
        yield testbed
    assert not testbed.namespaces(), "namespaces left behind"


@pytest.fixture(scope="module")
def deployment(bed: netns.Testbed, tmp_path_factory: pytest.TempPathFactory
               ) -> Iterator[Deployment]:
    _check_layout(manifest_mod.load(EXAMPLE))
    tmp = tmp_path_factory.mktemp("deploy")
    run_id = f"netns-{os.getpid()}"
    path = tmp / "netns.toml"
    _write_manifest(path, run_id)
    m = manifest_mod.load(path)
    _check_layout(m)
    sc = scenario_mod.load(m.scenario.name).with_duration(DURATION)
    launches: dict[str, Launch] = {}
    t0 = time.monotonic()
    try:
        _launch_hosts(bed, path, tmp, launches)
        dep = Deployment(bed, path, run_id, launches, tmp, sc)
        RESULTS["setup"] = {"kernel_netem": bed.netem, "speed": SPEED, "dt_s": DT,
                            "fusion_deadline_s": FUSION_DEADLINE,
                            "plant_deadline_s": PLANT_DEADLINE, "launched_monotonic": t0}
        yield dep
    finally:
        _stop_all(launches)
        _report(tmp_path_factory)


def _launch_hosts(bed: netns.Testbed, manifest: Path, tmp: Path,
                  launches: dict[str, Launch]) -> None:
    """``pac launch`` of ``manifest`` on each of the three hosts, in its namespace; each is
    added to ``launches`` as it starts, so that a failure part-way still stops those."""
    for name in ("plant", "west", "east"):
        log_dir = tmp / name
        log_dir.mkdir()
        with open(tmp / f"launch-{name}.log", "ab") as out:
            popen = subprocess.Popen(
                bed.host(name).exec_argv([sys.executable, "-m", "pac.cli", "launch",
                                          str(manifest), "--host", name, "--log-dir",
                                          str(log_dir), "--stop-timeout", "5"]),
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        launches[name] = Launch(name, popen, log_dir)


def _stop_all(launches: dict[str, Launch], key: str = "teardown") -> None:
    """SIGTERM every launch supervisor by pid; each stops its processes. Then no pid of the
    deployment may be left (what is, is killed by pid and fails the module)."""
    for launch in launches.values():
        if launch.popen.poll() is None:
            launch.snapshot()
            os.kill(launch.pid, signal.SIGTERM)
    codes, left = {}, {}
    for launch in launches.values():
        codes[launch.host] = netns.end_process(launch.pid, launch.popen, sig=signal.SIGCONT,
                                               timeout=30.0)
        still = netns.still_running(launch.seen)
        for pid in still:
            os.kill(pid, signal.SIGKILL)
        if still:
            left[launch.host] = still
    RESULTS[key] = {"launch_exit": codes, "left_running": left}
    assert not left, f"processes left after the launches stopped: {left}"
    assert all(c == 0 for c in codes.values()), f"launch exit statuses: {codes}"


def _report(tmp_path_factory: pytest.TempPathFactory) -> None:
    text = json.dumps(RESULTS, indent=2, default=str)
    out = tmp_path_factory.getbasetemp() / "netns_results.json"
    out.write_text(text + "\n")
    extra = os.environ.get("PAC_NETNS_RESULTS")
    if extra:
        Path(extra).write_text(text + "\n")
    print(f"\nmulti-host results ({out}):\n{text}")


@pytest.fixture
def watch(deployment: Deployment, request: pytest.FixtureRequest) -> Iterator[Watch]:
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", request.node.name)
    w = deployment.observe(name)
    try:
        yield w
    finally:
        w.stop()


# --------------------------------------------------------------------------- analysis


def _window(w: Watch, k0: int, k1: int) -> dict[str, Any]:
    """Ticks k0..k1-1 as the observer saw them: applied controls, who was in, rate."""
    applied = w.ev.applied()
    ks = list(range(k0, k1))
    missing_meas = [k for k in range(k0, k1 + 1) if k not in w.ev.m]
    missed = [k for k in ks if k not in applied]
    t_a, t_b = w.ev.m[k0][0], w.ev.m[k1][0]
    lat = [applied[k]["t"] - w.ev.m[k][0] for k in ks if k in applied]
    return {"ticks": len(ks), "missed": missed, "missing_measurements": missing_meas,
            "rate_hz": (k1 - k0) / (t_b - t_a) if t_b > t_a else 0.0,
            "included": {wid: sum(wid in applied[k]["alive"] for k in ks if k in applied)
                         for wid in WORKERS},
            "control_latency_s": {q: float(np.percentile(lat, p)) if lat else None
                                  for q, p in (("p50", 50), ("p90", 90), ("max", 100))}}


def _recorded(arrays: dict[str, np.ndarray], summary: dict[str, Any], k0: int, k1: int
              ) -> dict[str, Any]:
    """The same window from pac.observe.recording.recording_to_arrays (the plant's record's
    arrays)."""
    first = summary["first_tick"]
    sl = slice(k0 - first, k1 - first)
    fused = ~arrays["missed"][sl] & ~arrays["fallback"][sl]  # a fallback has no posterior
    return {"missed": int(arrays["missed"][sl].sum()),
            "fallback": int(arrays["fallback"][sl].sum()),
            "alive_ticks": dict(zip(WORKERS, arrays["alive"][sl].sum(axis=0).tolist(),
                                    strict=True)),
            "posterior_sums_to_1": bool(np.allclose(
                arrays["posterior"][0, sl][fused].sum(axis=1), 1.0, atol=1e-9))}


def _always(included: dict[str, int], wids: tuple[str, ...], ticks: int) -> bool:
    """Each of ``wids`` in every one of ``ticks`` applied controls."""
    return all(included[w] == ticks for w in wids)


def _assert_rate(win: dict[str, Any], what: str) -> None:
    assert abs(win["rate_hz"] - SPEED / DT) < 0.1 * SPEED / DT, (what, win["rate_hz"])


# --------------------------------------------------------------------------- tests


def _bank_manifest(path: Path, scenario_file: Path, sc: scenario_mod.Scenario) -> None:
    """The reference layout with the 64-worker bank, in lockstep, writing its run directory,
    in the security profile (tls endpoints, ``[security]``: certificates of ``pac certs
    --manifest`` in ``certs`` beside it); no spares (the profile has none)."""
    ids = sc.hypothesis_ids
    half = len(ids) // 2
    hosts = {"plant": ('plant = true\nfusion = ["a"]', ()), "west": ('fusion = ["b"]', ids[:half]),
             "east": ("", ids[half:])}
    lines = ["[scenario]", f'name = "{scenario_file}"', f'run = "bank-{os.getpid()}"',
             'mode = "lockstep"', 'out = "out"', f"duration = {sc.steps * sc.dt!r}",
             f"startup_timeout = {BANK_STARTUP_S!r}", "", "[security]", 'dir = "certs"', ""]
    for name, (roles, workers) in hosts.items():
        address = LAYOUT[name][0]
        lines += [f"[hosts.{name}]", f'address = "{address}"',
                  f'listen = "tls/{address}:{BANK_PORT}"', roles,
                  "workers = [" + ", ".join(f'"{w}"' for w in workers) + "]", "spares = 0", ""]
    path.write_text("\n".join(lines))


def test_64_workers_on_three_hosts_in_lockstep_equal_the_engine(
        bed: netns.Testbed, tmp_path: Path) -> None:
    """An 8 x 8 bank on the three hosts (32 workers and fusion b on west, 32 on east, the
    hub, plant and fusion a on `plant`), every link explicit and mutual TLS with access
    control by identity (the security profile, docs/security.md): every worker in every
    tick's fused control, no tick missed, and the trajectory and posterior equal the
    in-process engine's (the reference: fault-free lockstep equals it to 1e-9,
    docs/architecture.md §1)."""
    sc = grid_scenario(BANK, BANK_TICKS, tmp_path)
    path = tmp_path / "bank.toml"
    _bank_manifest(path, tmp_path / f"bank_{BANK}.toml", sc)
    m = manifest_mod.load(path)
    assert list(m.hypothesis_ids) == list(sc.hypothesis_ids)
    subprocess.run([sys.executable, "-m", "pac.cli", "certs", "--manifest", str(path), "--out",
                    str(tmp_path / "certs")], check=True, stdout=subprocess.DEVNULL, cwd=REPO,
                   timeout=120)
    launches: dict[str, Launch] = {}
    t0 = time.time()
    try:
        _launch_hosts(bed, path, tmp_path, launches)
        summary = tmp_path / "out" / "summary.json"
        plant_log = tmp_path / "plant" / "plant.log"
        end = time.monotonic() + BANK_TIMEOUT
        while not summary.exists():
            assert time.monotonic() < end, "the 64-worker run did not finish"
            # a host whose processes all ended (the run is over) ends its launch, exit 0
            assert all(ln.popen.poll() in (None, 0) for ln in launches.values()), \
                {ln.host: ln.popen.poll() for ln in launches.values()}
            for launch in launches.values():
                launch.snapshot()
            _IDLE.wait(0.2)
        log = plant_log.read_text(errors="replace")
    finally:
        _stop_all(launches, "bank_teardown")
    ready = re.search(r"^(\S+ \S+) plant INFO ready after", log, re.M)
    assert ready is not None, log[-2000:]
    started = time.mktime(time.strptime(ready[1].split(",")[0], "%Y-%m-%d %H:%M:%S"))
    sim = pac.load(tmp_path / "out")
    alive = np.asarray(sim["alive"]).reshape(-1, BANK)
    RESULTS["bank_64"] = {"startup_to_tick_0_s": round(started - t0, 1),
                          "ticks": sim.summary["loop"]["ticks"],
                          "missed": sim.summary["loop"]["missed_ticks"],
                          "silent": [w for w, a in zip(sc.hypothesis_ids, alive.T, strict=True)
                                     if not a.all()]}
    print("\nbank_64:", RESULTS["bank_64"])
    assert RESULTS["bank_64"]["silent"] == [] and RESULTS["bank_64"]["missed"] == 0
    assert sim.summary["loop"]["ticks"] == sc.steps
    ref = simulate(sc, mc=1, seed=0, compare=False).arrays
    for key in ("z", "u", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)


def test_loop_runs_across_three_hosts(deployment: Deployment, watch: Watch) -> None:
    """Plant and fusion a on `plant`, j1 j2 and fusion b on `west`, j3 j4 on `east`: ticks
    advance at 10/s, every worker is in the posterior of every applied control, both replicas
    publish, and no tick is missed over 10 s (100 ticks)."""
    t_ready = watch.wait_healthy(STARTUP_TIMEOUT)
    startup = t_ready - RESULTS["setup"]["launched_monotonic"]
    missed0 = deployment.plant_missed()
    k0 = watch.ev.tick_at(t_ready)
    assert k0 is not None
    k1 = watch.wait_ticks(100, t_ready, "of the healthy loop")
    win = _window(watch, k0, k1)
    fids = {c["fid"] for c in watch.ev.controls if k0 <= c["k"] < k1}
    plant_missed = deployment.plant_missed() - missed0
    arrays, summary = watch.arrays()
    rec = _recorded(arrays, summary, k0, k1)
    RESULTS["loop"] = {"startup_to_healthy_s": round(startup, 2), **win,
                       "replicas": sorted(fids), "plant_missed": plant_missed,
                       "recording": rec}
    print("\nloop:", RESULTS["loop"])
    assert not win["missing_measurements"] and not win["missed"], win
    assert plant_missed == 0 and rec["missed"] == 0
    assert _always(win["included"], WORKERS, win["ticks"]), win["included"]
    assert rec["alive_ticks"] == win["included"] and rec["posterior_sums_to_1"], rec
    assert fids == {"a", "b"}
    _assert_rate(win, "tick rate")
    # complete sets of reports are fused before the deadline, not at it
    assert win["control_latency_s"]["p50"] < FUSION_DEADLINE, win["control_latency_s"]


def _partition(dep: Deployment, w: Watch, key: str, cut: Callable[[], str],
               heal: Callable[[], None]) -> dict[str, Any]:
    """Cut east off, wait for its tokens to expire (lease) and HOLD_TICKS more (long enough
    for zenoh's reconnect back-off, 100 ms doubling, to reach its 1 s cap), heal, wait for
    j3 and j4 back in the applied control and 20 more ticks; measure and assert."""
    w.wait_healthy()
    missed0 = dep.plant_missed()
    mechanism = cut()
    t_cut = time.monotonic()
    k_cut = w.ev.tick_at(t_cut)
    assert k_cut is not None
    w.ev.wait(lambda: not (w.ev.alive_tokens("worker") & set(EAST)), LEASE_TIMEOUT,
              "east's liveliness tokens to vanish (lease)")
    t_gone = max(t for wid in EAST if (t := w.ev.token_event(wid, False, t_cut)) is not None)
    w.wait_ticks(HOLD_TICKS, time.monotonic(), "with east cut off")
    heal()
    t_heal = time.monotonic()
    k_heal = w.ev.tick_at(t_heal)
    assert k_heal is not None

    def rejoined() -> dict[str, Any] | None:
        return w.ev.first_control(lambda c: set(EAST) <= set(c["alive"]), t_heal)

    back = w.ev.wait(rejoined, REJOIN_TIMEOUT, "j3 and j4 back in the posterior")
    k_end = w.wait_ticks(20, time.monotonic(), "after the rejoin")
    applied = w.ev.applied()
    excl = [k for k in range(k_cut - 1, k_heal) if k in applied
            and not set(EAST) <= set(applied[k]["alive"])]
    assert excl, "east's workers were never excluded"
    k_excl = excl[0]
    k_back = back["k"]
    out_ks = range(k_excl, min(k_back, k_heal))
    win = _window(w, k_cut - 10, k_end)
    tokens_back = {wid: w.ev.token_event(wid, True, t_heal) for wid in EAST}
    plant_missed = dep.plant_missed() - missed0
    arrays, summary = w.arrays()
    rec = _recorded(arrays, summary, k_cut - 10, k_end)
    res = {
        "mechanism": mechanism,
        "exclusion_latency_ticks": k_excl - k_cut,
        "excluded_ticks": len(excl),
        "token_loss_after_cut_s": round(t_gone - t_cut, 3),
        "cut_duration_s": round(t_heal - t_cut, 3),
        "rejoin_latency_s": round(back["t"] - t_heal, 3),
        "rejoin_latency_ticks": k_back - k_heal,
        "tokens_back_after_heal_s": {wid: None if t is None else round(t - t_heal, 3)
                                     for wid, t in tokens_back.items()},
        "plant_missed": plant_missed, "window": win, "recording": rec,
    }
    RESULTS[key] = res
    print(f"\n{key}:", res)
    # the deadline excludes them from the tick in flight or the next one
    assert 0 <= k_excl - k_cut <= 2, res
    assert all(not set(EAST) & set(applied[k]["alive"]) for k in out_ks if k in applied), \
        "j3/j4 counted in while cut off"
    # the loop kept controlling with west's workers: every tick applied, at its rate, j1
    # and j2 in every one of them
    assert not win["missed"] and not win["missing_measurements"], win
    assert plant_missed == 0 and rec["missed"] == 0, (plant_missed, rec)
    assert _always(win["included"], ("j1", "j2"), win["ticks"]), win["included"]
    assert rec["posterior_sums_to_1"]
    _assert_rate(win, "tick rate through cut and heal")
    # rejoined for good: every worker in every applied control from the rejoin on
    tail = {wid: sum(wid in applied[k]["alive"] for k in range(k_back, k_end) if k in applied)
            for wid in WORKERS}
    res["after_rejoin"] = {"ticks": k_end - k_back, "included": tail}
    assert _always(tail, WORKERS, k_end - k_back), ("did not stay in", tail)
    # docs/architecture.md §7: within about 2 s (lease 2 s, retry <= 1 s); bound with CI margin
    assert res["rejoin_latency_s"] < 6.0, res
    return res


@pytest.mark.parametrize("side", ["host", "bridge"])
def test_link_down_partition_east_excluded_then_rejoins(deployment: Deployment, watch: Watch,
                                                        side: str) -> None:
    """`ip link set ... down` on east's link (inside east, or its bridge port): j3, j4 drop
    out at the deadline, the loop goes on with west's workers without a missed tick; link up:
    they hand off from the fused state and rejoin, measured in seconds after the heal."""
    bed = deployment.bed
    dev = "pac0 in east" if side == "host" else "b-east on the bridge"

    def cut() -> str:
        bed.set_link("east", False, side)
        return f"ip link set {dev} down"

    _partition(deployment, watch, f"link_down_{side}", cut,
               lambda: bed.set_link("east", True, side))


def test_loss_100_partition_east_excluded_then_rejoins(deployment: Deployment,
                                                       watch: Watch) -> None:
    """The same cut with the link up and every packet dropped (``tc qdisc ... netem loss
    100%``, or ``pfifo limit 0`` without sch_netem) on both ends of east's link; heal by
    removing the qdiscs."""
    bed = deployment.bed
    _partition(deployment, watch, "loss_100", lambda: "tc qdisc " + bed.drop_all("east"),
               lambda: bed.clear_qdiscs("east"))


def test_delay_and_loss_on_a_worker_link_late_reports_never_block(deployment: Deployment,
                                                                  watch: Watch) -> None:
    """40 ms delay, then 30 % loss, on the egress of east's link (east holds j3 and j4; the
    link is per host). Delay: every report of j3/j4 arrives after fusion's 30 ms deadline, so
    they are excluded nearly every tick while their tokens stay; loss: TCP retransmissions
    (>= 200 ms) make some reports late. Neither blocks a tick: none missed (the plant's own
    count), 10 ticks/s, the median control latency at fusion's 30 ms deadline, below the 40 ms
    a wait for the late reports would take. Then clear: j3 and j4 back."""
    bed = deployment.bed
    res: dict[str, Any] = {}
    w = watch
    for phase, kw in (("delay", {"delay_ms": DELAY_MS}), ("loss", {"loss_pct": LOSS_PCT})):
        w.wait_healthy()
        missed0 = deployment.plant_missed()
        mechanism = bed.impair("east", **kw)
        t_on = time.monotonic()
        k_on = w.ev.tick_at(t_on)
        assert k_on is not None
        k_end = w.wait_ticks(60, t_on, f"under {phase}")
        bed.clear_impairment("east")
        t_off = time.monotonic()
        k_a = k_on + 5  # from 0.5 s in: the impairment is in force
        win = _window(w, k_a, k_end)
        lateness = {}
        for wid in EAST:
            lag = [t - w.ev.m[k][0] for t, k in w.ev.reports.get(wid, []) if
                   k_a <= k < k_end and k in w.ev.m]
            lateness[wid] = {"reports": len(lag),
                             "p50_s": round(float(np.median(lag)), 4) if lag else None}
        def all_back(after: float = t_off) -> dict[str, Any] | None:
            return w.ev.first_control(lambda c: set(c["alive"]) == set(WORKERS), after)

        back = w.ev.wait(all_back, REJOIN_TIMEOUT, f"all workers back after {phase}")
        lost = [wid for wid in EAST
                if (t := w.ev.token_event(wid, False, t_on)) is not None and t < t_off]
        res[phase] = {"mechanism": mechanism, **win, "k": (k_a, k_end),
                      "excluded_fraction": {wid: round(1 - win["included"][wid] / win["ticks"],
                                                       3) for wid in EAST},
                      "report_lag_at_observer": lateness, "east_tokens_lost": lost,
                      "plant_missed": deployment.plant_missed() - missed0,
                      "back_after_clear_s": round(back["t"] - t_off, 3)}
        print(f"\n{phase}:", res[phase])
    arrays, summary = watch.arrays()
    for r in res.values():
        r["recording"] = _recorded(arrays, summary, *r["k"])
    RESULTS["delay_loss"] = res
    for phase, r in res.items():
        assert not r["missed"] and not r["missing_measurements"], (phase, r)
        assert r["plant_missed"] == 0 and r["recording"]["missed"] == 0, (phase, r)
        _assert_rate(r, f"tick rate under {phase}")
        # never blocks: the fusion waits its 30 ms deadline, not for the late reports
        # (waiting for them would put the median at or above the 40 ms delay)
        assert r["control_latency_s"]["p50"] < DELAY_MS / 1000.0, (phase, r)
        assert _always(r["included"], ("j1", "j2"), r["ticks"]), (phase, r)
        assert r["back_after_clear_s"] < 6.0, (phase, r)
    assert min(res["delay"]["excluded_fraction"].values()) >= 0.8, res["delay"]
    assert max(res["loss"]["excluded_fraction"].values()) > 0.0, res["loss"]
