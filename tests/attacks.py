"""Attacks on a running ``pac`` loop from outside, as a second team's client would make them
(docs/security.md, "Attacks: before and after"; tests/system/test_attacks.py asserts,
bench/bench_attacks.py measures).

Every attacker is a zenoh session of its own on the run's hub, plain profile
(:func:`attacker_bus`: ``ZenohBus(client_config(endpoint))``, as in
tests/system/test_hostile.py), that knows what anyone on the mesh can see: the run id (in every
message), the current tick (a :class:`TickTracker` on ``plant/measurement``), other processes'
messages. Each ``start_*`` function starts nothing but the attacker: it takes the attacker's
bus, the run id and the tracker, and returns an :class:`Attack` (a daemon thread doing the
attacker's work, stopped by :meth:`Attack.stop`, which also undeclares its tokens and
queryables).

Payloads are built with msgpack directly, never with :mod:`pac.wire`'s classes: an attacker
does not go through the victim's constructors, and a fix may make them refuse these values.

The second half of the module runs one attack against a ``pac run`` loop (:class:`Case`,
:func:`run_case`: the loop of :class:`pac.deploy.run.DistributedRun`, the attacker, the test's own
signals to real pids, bounded waits) and measures what happened (:class:`Outcome`); the test
file and the bench share it, so that the bench's numbers are the tests' runs.

References used by the checks: the in-process engine ``pac.engine.simulate.simulate(sc, mc=1,
seed, compare=False)`` for the same seed is the trajectory of a fault-free lockstep run to
1e-9 (README, "The distributed loop"; tests/system/test_hostile.py); the wire protocol is
docs/protocol.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import msgpack
import numpy as np
import zenoh
from pki import issue_certs

from pac import wire
from pac.bus import BusError, Handle, ZenohBus, client_config, free_tcp_port, security
from pac.core import scenario
from pac.core.scenario import Scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig
from pac.engine.result import Simulation
from pac.engine.simulate import simulate

V = wire.DEFAULT_VEHICLE
SEED = 6
#: sim1 shortened to 20 s: 200 ticks (lockstep: ~2-3 s of loop on the shared 2-core machine;
#: real time at speed 2: 10 s).
DURATION_S = 20.0
#: the real-time cases whose attack starts at tick 20 (or whose fault comes at KILL_J1_AT_S)
#: and that are judged by the ticks after it: 100 ticks, 5 s of wall time at speed 2
RT_DURATION_S = 10.0
STARTUP_TIMEOUT = 60.0  # bound on the loop's first tick [s] (start-up measured 6-15 s here)
RUN_TIMEOUT = 30.0  # bound on the loop's run after its first tick [s] (see Case.timeout)
ENGINE_ATOL = 1e-9
COMPARED = ("z", "u", "x_true", "x_hat", "posterior")


def attacker_bus(endpoint: str, certs: Path | None = None,
                 identity: str | None = None) -> ZenohBus:
    """The attacker's own session: a client of the run's hub (the one endpoint a run
    documents; the hub, a zenoh router, routes what it sends to every process of the run and
    everything they publish to it). With ``certs`` (the secure profile) it holds the
    certificate of ``identity``: a process of the run's own that lies."""
    cfg = client_config(endpoint)
    if certs is not None:
        assert identity is not None
        cfg = security.secure(cfg, certs, identity)
    return ZenohBus(cfg)


def pack(m: dict[str, Any]) -> bytes:
    out: bytes = msgpack.packb(m, use_bin_type=True, use_single_float=False)
    return out


def unpack(payload: bytes) -> dict[str, Any]:
    m: dict[str, Any] = msgpack.unpackb(payload, raw=False)
    return m


# ----------------------------------------------------------------------------- the tick


class TickTracker:
    """The loop's real tick as the attacker sees it: measurements of this run, in order, a few
    ticks at a time (forged far-future measurements, the attacker's own included, do not move
    it). ``last`` is the payload of the newest real measurement, ``epoch`` the plant's epoch
    (as on the mesh: every measurement carries it)."""

    MAX_STEP = 100

    def __init__(self, run_id: str, steps: int) -> None:
        self.run_id, self.steps = run_id, steps
        self.tick = -1
        self.last: bytes | None = None
        self.epoch = 1
        self._cond = threading.Condition()

    def attach(self, bus: ZenohBus) -> Handle:
        return bus.subscribe(wire.measurement_key(V), self.on_sample)

    def on_sample(self, key: str, payload: bytes) -> None:  # zenoh thread: cheap, no bus calls
        if len(payload) > 256:  # a real measurement is ~80 bytes
            return
        m = wire.try_decode(wire.decode_measurement, payload, None, run=self.run_id)
        if m is None or not self.tick < m.k < min(self.steps, max(self.tick, 0) + self.MAX_STEP):
            return
        with self._cond:
            self.tick, self.last, self.epoch = m.k, payload, m.epoch
            self._cond.notify_all()

    def wait(self, k: int, timeout: float) -> bool:
        """Until the loop has published tick ``k`` (bounded)."""
        end = time.monotonic() + timeout
        with self._cond:
            while self.tick < k:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    def next_tick(self, after: int, timeout: float) -> int | None:
        """The newest tick once it is beyond ``after``, or None after ``timeout``."""
        return self.tick if self.wait(after + 1, timeout) else None

    @property
    def finished(self) -> bool:
        return self.tick >= self.steps - 1


# ----------------------------------------------------------------------------- the attacks


class Attack:
    """One attacker at work: ``body(self)`` on a daemon thread. ``stats`` says what it did;
    ``handles`` (tokens, queryables, subscribers) stay declared until :meth:`stop`."""

    def __init__(self, name: str, body: Callable[[Attack], None]) -> None:
        self.name = name
        self.stats: dict[str, Any] = {}
        self.handles: list[Handle] = []
        self.stopping = threading.Event()
        self.done = threading.Event()
        self.errors: list[BaseException] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, args=(body,), daemon=True,
                                        name=f"attack-{name}")
        self._thread.start()

    def _run(self, body: Callable[[Attack], None]) -> None:
        try:
            body(self)
        except BaseException as exc:  # re-raised on the caller's thread by check()
            self.errors.append(exc)
        finally:
            self.done.set()

    def count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.stats[key] = self.stats.get(key, 0) + n

    def sleep(self, seconds: float) -> bool:
        """A bounded pause; True if the attack is being stopped."""
        return self.stopping.wait(seconds)

    def stop(self, timeout: float = 15.0) -> None:
        self.stopping.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.errors.append(RuntimeError(f"attack {self.name} did not stop in {timeout} s"))
        for h in self.handles:
            h.close()

    def check(self) -> None:
        if self.errors:
            raise self.errors[0]


def _wait_start(a: Attack, tracker: TickTracker, at_tick: int, timeout: float) -> bool:
    """Wait (bounded, interruptible by stop) until the loop reaches ``at_tick``."""
    end = time.monotonic() + timeout
    while not a.stopping.is_set() and time.monotonic() < end:
        if tracker.wait(at_tick, 0.1):
            a.stats["started_at_tick"] = tracker.tick
            return True
    a.stats["not_started"] = f"tick {at_tick} not reached (tracker at {tracker.tick})"
    return False


def _sym(x: float) -> list[list[float]]:
    return [[x, 0.0, 0.0], [0.0, x, 0.0], [0.0, 0.0, x]]


# 1. heading commands ---------------------------------------------------------------------

def start_heading_commands(bus: ZenohBus, run_id: str, tracker: TickTracker,
                           psi_values: Sequence[float], *, at_tick: int = 20, every: int = 40,
                           timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``{v: 1, psi_cmd: value}`` on ``cmd/heading`` (no run field: accepted by any run), the
    i-th value at tick ``at_tick + i·every``."""

    def body(a: Attack) -> None:
        a.stats["sent"] = []
        for i, psi in enumerate(psi_values):
            if not _wait_start(a, tracker, at_tick + i * every, timeout):
                return
            bus.publish(wire.heading_cmd_key(V),
                        pack({"v": wire.PROTOCOL_VERSION, "psi_cmd": float(psi)}))
            a.stats["sent"].append((tracker.tick, psi))

    return Attack("heading", body)


def put_blocking(bus: ZenohBus, key: str, payload: bytes) -> None:
    """A put that waits for room in the session's queue instead of being dropped: the
    attacker is a client whose every message passes the run's hub, where a token flood fills
    the queue towards the plant; so each command reaches the plant (the strongest attack, and
    an exact count of what the plant must refuse)."""
    bus.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def start_heading_flood(bus: ZenohBus, run_id: str, tracker: TickTracker, *, n: int = 20_000,
                        psi: float = 1e6, at_tick: int = 5, far_k: int | None = None,
                        per_s: float | None = None, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``n`` commands (±``psi`` alternately), as fast as the session takes them or at most
    ``per_s`` a second, each at least 1/``per_s`` after the one before (under the plant's rate
    limit, a token bucket of as many a second, so that each is taken). With ``far_k`` the i-th is
    for the tick ``far_k - i`` (far in the future, each its own tick: each would take a slot
    of a schedule without a horizon)."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        key, t0 = wire.heading_cmd_key(V), time.monotonic()
        payloads = [pack({"v": wire.PROTOCOL_VERSION, "psi_cmd": psi}),
                    pack({"v": wire.PROTOCOL_VERSION, "psi_cmd": -psi})]
        sent = 0
        while sent < n and not a.stopping.is_set():
            if far_k is None:
                put_blocking(bus, key, payloads[sent % 2])
            else:
                put_blocking(bus, key, pack({"v": wire.PROTOCOL_VERSION,
                                       "psi_cmd": psi if sent % 2 == 0 else -psi,
                                       "k": far_k - sent}))
            sent += 1
            # paced from the put before, not from a schedule: a stall of this thread (the
            # token flood shares its process) is never made up by a burst over the limit
            if per_s is not None and a.sleep(1.0 / per_s):
                break
        a.stats.update(sent=sent, seconds=time.monotonic() - t0, ended_at_tick=tracker.tick)

    return Attack("heading-flood", body)


def start_operator_command(bus: ZenohBus, run_id: str, tracker: TickTracker, *, after: Attack,
                           psi: float, ahead: int = 500,
                           timeout: float = STARTUP_TIMEOUT) -> Attack:
    """Not an attack: the operator's real command ``{v, run, psi_cmd, k}`` once ``after`` is
    done, for the tick ``ahead`` ticks after the loop's; ``stats["command"]`` is (k, psi),
    what the engine's reference must be given (:meth:`Outcome.reference`). A lockstep loop
    runs 100-400 ticks a second and a token flood in the hub's queues delays the command by
    up to 0.6 s (docs/security.md, "Liveliness token flood"), so it is sent 500 ticks ahead
    (within the plant's horizon of 600)."""

    def body(a: Attack) -> None:
        if not after.done.wait(timeout):
            a.stats["not_started"] = f"{after.name} not done within {timeout} s"
            return
        k = tracker.tick + ahead
        put_blocking(bus, wire.heading_cmd_key(V), pack({"v": wire.PROTOCOL_VERSION,
                                                          "run": run_id, "psi_cmd": psi,
                                                          "k": k}))
        a.stats.update(command=(k, psi), sent_at_tick=tracker.tick)

    return Attack("operator", body)


# 2. worker reports -------------------------------------------------------------------------

def _report_copier(a: Attack, bus: ZenohBus, run_id: str, wid: str
                   ) -> queue.Queue[tuple[int, dict[str, Any]]]:
    """A subscription to ``wid``'s real reports: (k, msgpack map) of each, in arrival order."""
    q: queue.Queue[tuple[int, dict[str, Any]]] = queue.Queue(maxsize=10_000)

    def on_report(key: str, payload: bytes) -> None:  # zenoh thread: decode and enqueue only
        rep = wire.try_decode(wire.decode_worker_report, payload, None, run=run_id)
        if rep is not None and rep.wid == wid and not q.full():
            q.put((rep.k, unpack(payload)))

    a.handles.append(bus.subscribe(wire.worker_report_key(V, wid), on_report))
    return q


def _real_report(a: Attack, q: queue.Queue[tuple[int, dict[str, Any]]], at_tick: int,
                 timeout: float) -> dict[str, Any] | None:
    end = time.monotonic() + timeout
    while not a.stopping.is_set() and time.monotonic() < end:
        try:
            k, m = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if k >= at_tick:
            a.stats["copied_tick"] = k
            return m
    a.stats["not_started"] = f"no report of tick >= {at_tick}"
    return None


RESEND_PERIOD_S = 0.0005
RESEND_MAX_S = 3.0


def _resend_until_fused(a: Attack, bus: ZenohBus, tracker: TickTracker, key: str,
                        payload: bytes, k: int) -> int:
    """Publish ``payload`` (a forged report of tick ``k``) every RESEND_PERIOD_S until the
    loop has moved past tick k (the plant's measurement k + 1 is seen: k was fused and
    applied), at most RESEND_MAX_S. Fusion keeps the last report of a worker for a tick, so a
    forgery sent once before the real report is replaced by it and one sent once after it
    mostly comes too late (sent once, neither changes the loop); re-sent, it is
    the report fusion holds when the tick completes. Returns how many were sent."""
    end, sent = time.monotonic() + RESEND_MAX_S, 0
    while tracker.tick <= k and time.monotonic() < end and not a.stopping.is_set():
        bus.publish(key, payload)
        sent += 1
        a.stopping.wait(RESEND_PERIOD_S)
    return sent


def start_report_extremes(bus: ZenohBus, run_id: str, tracker: TickTracker, *, wid: str,
                          theta: dict[str, float], at_tick: int = 20, ticks: int = 3,
                          timeout: float = STARTUP_TIMEOUT) -> Attack:
    """A report of ``wid`` (its theta, this run) for a tick ahead (the current tick + 2: the
    attacker may start a tick late under load) with finite extremes: x = (1e308,)*3, P =
    1e308·I, u = 1e308, loglik -1; re-sent until that tick is fused
    (:func:`_resend_until_fused`); then the same for the next ticks, ``ticks`` in all (for
    one tick alone the forgery can miss: when the real report is the last one fusion waits
    for, it completes the tick before a re-sent forgery replaces it)."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        a.stats["forged_ticks"], a.stats["sent"] = [], 0
        while len(a.stats["forged_ticks"]) < ticks and not a.stopping.is_set():
            k = tracker.tick + 2
            payload = pack({"v": wire.PROTOCOL_VERSION, "run": run_id, "epoch": tracker.epoch,
                            "k": k, "wid": wid, "theta": dict(theta),
                            "loglik": -1.0, "u": 1e308, "x": [1e308, 1e308, 1e308],
                            "P": _sym(1e308)})
            a.stats["forged_ticks"].append(k)
            a.stats["sent"] += _resend_until_fused(a, bus, tracker,
                                                   wire.worker_report_key(V, wid), payload, k)

    return Attack("report-extremes", body)


def start_report_loglik(bus: ZenohBus, run_id: str, tracker: TickTracker, *, wid: str,
                        loglik: float = 50.0, at_tick: int = 20, ticks: int = 3,
                        timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``wid``'s newest real report (copied from the mesh) with ``loglik`` (ℓ = +50 is
    impossible: ℓ ≤ -½·ln(2πR)), its other fields as measured (plausible), as the report of
    the current tick + 2 (ahead: the attacker's copy may come a tick late under load),
    re-sent until that tick is fused (:func:`_resend_until_fused`); then the same for the
    next ticks, ``ticks`` in all (one lands unless the real report of its tick is the last
    fusion waits for: about one tick in four)."""

    def body(a: Attack) -> None:
        q = _report_copier(a, bus, run_id, wid)
        m = _real_report(a, q, at_tick, timeout)
        a.stats["forged_ticks"], a.stats["sent"] = [], 0
        while m is not None and len(a.stats["forged_ticks"]) < ticks:
            while not q.empty():  # the newest copy
                m = q.get_nowait()[1]
            k = tracker.tick + 2
            payload = pack(m | {"k": k, "loglik": loglik})
            a.stats["forged_ticks"].append(k)
            a.stats["sent"] += _resend_until_fused(a, bus, tracker,
                                                   wire.worker_report_key(V, wid), payload, k)

    return Attack("report-loglik", body)


def start_report_future(bus: ZenohBus, run_id: str, tracker: TickTracker, *, wid: str,
                        loglik: float = 50.0, ahead: int = 50, at_tick: int = 20,
                        timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``wid``'s real report of tick k (k >= at_tick) copied to ticks k+1 … k+ahead with
    ``loglik``, all published at once, ahead of time."""

    def body(a: Attack) -> None:
        q = _report_copier(a, bus, run_id, wid)
        m = _real_report(a, q, at_tick, timeout)
        if m is None:
            return
        k = int(m["k"])
        for j in range(k + 1, k + ahead + 1):
            bus.publish(wire.worker_report_key(V, wid), pack(m | {"k": j, "loglik": loglik}))
        a.stats["forged_ticks"] = (k + 1, k + ahead)
        a.stats["published_at_tick"] = tracker.tick

    return Attack("report-future", body)


# 9. a babbling or lying worker -----------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _offline(sc: Scenario) -> dict[str, Any]:
    """What anyone knows of the bank from the scenario alone: each hypothesis's offline
    covariances, innovation variances and LQ gains (pac.core.bank, paper §V)."""
    from pac.core import bank

    return dict(zip(sc.hypothesis_ids, bank.hypothesis_sequences(sc), strict=True))


def _offline_plausible(sc: Scenario, run_id: str, epoch: int, wid: str, k: int,
                       x: Sequence[float], psi_cmd: float, loglik: float | None = None
                       ) -> dict[str, Any]:
    """A report of ``wid`` for tick k that every measurement-free rule accepts: P = P_i(k|k),
    ℓ at most the bound −½·ln 2πS_i(k) (at it unless ``loglik``), u = −L_i(k)(x − x_ref)."""
    seq = _offline(sc)[wid]
    P = seq.covariance(k)
    bound = -0.5 * math.log(2.0 * math.pi * seq.innovation_variance(k)[0, 0])
    L = seq.gain(k)
    u = -float(L[0] * (x[0] - psi_cmd) + L[1] * x[1] + L[2] * x[2])
    return {"v": wire.PROTOCOL_VERSION, "run": run_id, "epoch": epoch, "k": k, "wid": wid,
            "theta": _theta(sc, wid),
            "loglik": bound if loglik is None else min(loglik, bound), "u": u,
            "x": [float(v) for v in x],
            "P": [[float(v) for v in row] for row in 0.5 * (P + P.T)]}


def _each_measurement(tracker: TickTracker, send: Callable[[int, dict[str, Any]], int],
                      at_tick: int, timeout: float) -> Callable[[Attack], None]:
    """An attack's body that, from ``at_tick``, calls ``send(k, m)`` as soon as the mesh's
    measurement ``m`` of each new tick k is seen, until the run ends; ``sent`` counts what
    ``send`` says it put, ``last_tick`` is the last k."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        k = tracker.tick - 1
        a.stats["sent"] = 0
        while not a.stopping.is_set() and not tracker.finished:
            nxt = tracker.next_tick(k, 0.2)
            if nxt is None or tracker.last is None:
                continue
            k = nxt
            a.count("sent", send(k, unpack(tracker.last)))
        a.stats["last_tick"] = k

    return body


def start_report_babble(bus: ZenohBus, run_id: str, tracker: TickTracker, sc: Scenario, *,
                        wid: str, per_tick: int = 4, at_tick: int = 20,
                        timeout: float = STARTUP_TIMEOUT) -> Attack:
    """As soon as z(k) is seen, ``per_tick`` reports of ``wid`` for tick k + 1, each
    plausible by every rule that needs no measurement (``_offline_plausible``, ψ_cmd of z(k))
    but not its filter's output (x = the last real x̂ of the mesh's measurement, z(k),
    shifted by 1, 2, … degrees): ahead of the real report, they fill fusion's candidate
    slots; one alone, ahead of z(k + 1), opened tick k + 1 at fusion. ``bus`` may be the
    worker's own identity (the secure profile's babbling worker)."""

    key = wire.worker_report_key(V, wid)

    def send(k: int, m: dict[str, Any]) -> int:
        for n in range(per_tick):
            bus.publish(key, pack(_offline_plausible(
                sc, run_id, int(m["epoch"]), wid, k + 1, (float(m["z"]) + n + 1.0, 0.0, 0.0),
                float(m["psi_cmd"]))))
        return per_tick

    return Attack(f"babble-{wid}", _each_measurement(tracker, send, at_tick, timeout))


BATCH_JUNK_ENTRIES = wire.MAX_BATCH + 1  # the oversize batch: one entry more than a batch holds


def _forged_batches(sc: Scenario, run_id: str, m: dict[str, Any], k: int
                    ) -> list[tuple[str, bytes]]:
    """The (key, payload) of :func:`start_report_batches` at the measurement ``m`` of tick k."""
    epoch, z, psi = int(m["epoch"]), float(m["z"]), float(m["psi_cmd"])

    def entry(wid: str, j: int, dx: float, of: str | None = None) -> dict[str, Any]:
        return _offline_plausible(sc, run_id, epoch, of or wid, j, (z + dx, 0.0, 0.0),
                                  psi) | {"wid": wid}

    def batch(ident: str, entries: list[dict[str, Any]]) -> tuple[str, bytes]:
        return wire.worker_batch_key(V, ident), pack(
            {"v": wire.PROTOCOL_VERSION, "id": ident, "reports": entries})

    return [(wire.worker_batch_key(V, "j1"), b"\x93\x01junk"),
            batch("j2", [entry("j2", k, 1.0), entry("j3", k + 1, 2.0)]),
            batch("j9", [entry("j9", k, 0.0, "j2"), entry("j10", k, 0.0, "j2")]),
            batch("j3", [entry(f"f{i}", k, 0.0, "j2") for i in range(BATCH_JUNK_ENTRIES)])]


def start_report_batches(bus: ZenohBus, run_id: str, tracker: TickTracker, sc: Scenario, *,
                         at_tick: int = 20, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """As soon as z(k) is seen, on the batch keys of a worker process of several hypotheses
    (``worker/<id>/reports``, docs/protocol.md §6.3.1), built with msgpack directly: junk
    bytes on ``worker/j1/reports``; a batch of two entries every measurement-free rule
    accepts but no filter made (j2 with x = z(k) + 1° for tick k, j3 with z(k) + 2° for
    k + 1: the exact check must refuse them, the real reports must still be fused); a batch
    of ids not in the bank (j9, j10); a batch of :data:`BATCH_JUNK_ENTRIES` entries
    (``range``, more than a batch holds)."""

    def send(k: int, m: dict[str, Any]) -> int:
        forged = _forged_batches(sc, run_id, m, k)
        for key, payload in forged:
            bus.publish(key, payload)
        return len(forged)

    return Attack("report-batches", _each_measurement(tracker, send, at_tick, timeout))


def start_drifting_forger(bus: ZenohBus, run_id: str, tracker: TickTracker, sc: Scenario, *,
                          wid: str, drift: float = 0.05, at_tick: int = 20,
                          timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``wid``'s own filter (``pac.workers.hypothesis.HypothesisFilter`` on every
    measurement of the mesh) with a bias on its heading estimate that grows by ``drift``
    degrees a tick from ``at_tick``; the exact P, ℓ at its bound and u = −L_i(k)(x̂ + bias −
    x_ref): every measurement-free rule holds. It starts from the real worker's estimate (its
    first report the attacker sees). Published on ``wid``'s key as soon as z(k) is seen,
    twice."""
    from pac.workers.hypothesis import HypothesisFilter

    def body(a: Attack) -> None:
        q: queue.Queue[bytes] = queue.Queue(maxsize=100_000)

        def on_measurement(key: str, payload: bytes) -> None:  # zenoh thread: enqueue only
            if not q.full():
                q.put(payload)

        reports = _report_copier(a, bus, run_id, wid)
        a.handles.append(bus.subscribe(wire.measurement_key(V), on_measurement))
        h = {h.id: h for h in sc.hypotheses}[wid]
        f = HypothesisFilter(sc, h, _offline(sc)[wid])
        key = wire.worker_report_key(V, wid)
        a.stats["sent"] = 0
        end = time.monotonic() + timeout + RUN_TIMEOUT
        while not a.stopping.is_set() and time.monotonic() < end and not tracker.finished:
            try:
                payload = q.get(timeout=0.1)
            except queue.Empty:
                continue
            m = wire.try_decode(wire.decode_measurement, payload, None, run=run_id)
            while f.k is None and not reports.empty():  # start from the real j2's estimate
                k0, rep = reports.get_nowait()
                f.hand_off(k0, np.array(rep["x"], dtype=float))
            if m is None or f.k is None or m.k <= f.k:
                continue
            if m.k > f.k + 1:
                f.hand_off(m.k - 1, f.x)  # a measurement it missed: go on from its own
            out = f.step(m.k, m.z, m.u_applied, m.psi_cmd)
            if m.k < at_tick:
                continue
            bias = drift * (m.k - at_tick + 1)
            x = (float(out.x[0]) + bias, float(out.x[1]), float(out.x[2]))
            body_ = pack(_offline_plausible(sc, run_id, m.epoch, wid, m.k, x, m.psi_cmd,
                                            loglik=0.0))
            bus.publish(key, body_)
            bus.publish(key, body_)
            a.count("sent", 2)
        a.stats["last_tick"] = f.k

    return Attack(f"forger-{wid}", body)


# 3. measurements ---------------------------------------------------------------------------

def start_measurement_jump(bus: ZenohBus, run_id: str, tracker: TickTracker, *, jump: int,
                           at_tick: int = 20, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """One copy of a real measurement (the newest the attacker has seen, tick >= at_tick)
    re-published with k + ``jump`` (right run id, every other field as measured)."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout) or tracker.last is None:
            return
        m = unpack(tracker.last)
        forged = m | {"k": int(m["k"]) + jump}
        bus.publish(wire.measurement_key(V), pack(forged))
        a.stats.update(copied_tick=m["k"], forged_tick=forged["k"])

    return Attack(f"measurement+{jump}", body)


def start_measurement_pair(bus: ZenohBus, run_id: str, tracker: TickTracker, *, jump: int,
                           at_tick: int = 20, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """Two copies of a real measurement (the newest seen, tick >= at_tick) re-published with
    k + ``jump`` and k + ``jump`` + 1, one after the other: a jump "confirmed" by its next
    tick, every other field (run, epoch, u_applied) as measured."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout) or tracker.last is None:
            return
        m = unpack(tracker.last)
        for j in (jump, jump + 1):
            bus.publish(wire.measurement_key(V), pack(m | {"k": int(m["k"]) + j}))
        a.stats.update(copied_tick=m["k"], forged_ticks=(m["k"] + jump, m["k"] + jump + 1))

    return Attack(f"measurement+{jump},+{jump + 1}", body)


# 3b. a previous run's messages ---------------------------------------------------------------

#: The keys a replay takes from a previous run: measurements, reports, controls.
REPLAYED_KINDS: Final = (wire.KeyKind.MEASUREMENT, wire.KeyKind.WORKER_REPORT,
                         wire.KeyKind.FUSION_CONTROL)


def record_run(out: Path, run_id: str, duration: float = DURATION_S, *,
               seed: int = SEED) -> list[tuple[int, str, bytes]]:
    """A lockstep run of sim1 under ``run_id`` as an outsider records it: ``(k, key,
    payload)`` of every measurement, report and control, in order of arrival."""
    sc = scenario.load("sim1").with_duration(duration)
    cfg = RunConfig(scenario=sc, out=out, seed=seed, speed=None, run_id=run_id,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    got: list[tuple[int, str, bytes]] = []
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes) -> None:  # zenoh thread: append only
        try:
            kind = wire.parse_key(key).kind
        except wire.WireError:
            return
        if kind in REPLAYED_KINDS:
            with lock:
                got.append((int(unpack(payload)["k"]), key, bytes(payload)))

    with DistributedRun(cfg) as dr:
        bus = attacker_bus(cfg.endpoint)
        try:
            bus.subscribe(wire.vehicle_expr(V), on_sample)
            dr.wait(timeout=RUN_TIMEOUT)
        finally:
            bus.close()
    with lock:
        return list(got)


def start_replay(bus: ZenohBus, run_id: str, tracker: TickTracker,
                 recording: Sequence[tuple[int, str, bytes]], *, before_tick: int,
                 at_tick: int = 1, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """A previous run's recorded messages (:func:`record_run`, the same run id) of the ticks
    before ``before_tick`` published into this run, each as soon as this run has reached its
    tick (then it is a message of the current tick, the most it can do), with congestion
    control BLOCK so that none is dropped on the way. The run's last tick is left out: the
    plant ends with it, and a replay of it may come after the plant stopped counting."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        sent: dict[str, int] = {}
        for k, key, payload in recording:
            if k >= before_tick:
                continue
            if not tracker.wait(k, 10.0) or a.stopping.is_set():
                break
            put_blocking(bus, key, payload)
            kind = wire.parse_key(key).kind.value
            sent[kind] = sent.get(kind, 0) + 1
        a.stats["sent"] = sent

    return Attack("replay", body)


# 4. controls -------------------------------------------------------------------------------

def start_forged_controls(bus: ZenohBus, run_id: str, tracker: TickTracker, *, key_fid: str,
                          payload_fid: str, ids: Sequence[str], u: float = 50.0,
                          at_tick: int = 20, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """For every tick from ``at_tick``, as soon as its measurement is seen, a FusionControl of
    that tick with ``u`` on ``fusion/<key_fid>/control`` whose payload says ``payload_fid``
    (a plausible posterior over ``ids``, x = 0)."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        key = wire.fusion_control_key(V, key_fid)
        post = {w: 1.0 / len(ids) for w in ids}
        k = tracker.tick - 1
        while not a.stopping.is_set() and not (tracker.finished and k >= tracker.tick):
            nxt = tracker.next_tick(k, 0.2)
            if nxt is None:
                continue
            k = nxt
            bus.publish(key, pack({
                "v": wire.PROTOCOL_VERSION, "run": run_id, "epoch": tracker.epoch, "k": k,
                "fid": payload_fid, "u": u, "posterior": post,
                "x": [0.0, 0.0, 0.0], "alive": list(ids), "missing": [], "fallback": False,
                "rejected": 0}))
            a.count("sent")
        a.stats["last_tick"] = k

    return Attack(f"control-{key_fid}-{payload_fid}", body)


# 5. hand-off state -------------------------------------------------------------------------

def start_forged_state(bus: ZenohBus, run_id: str, tracker: TickTracker, *,
                       fids: Sequence[str], ids: Sequence[str], ahead: int = 10_000,
                       x: Sequence[float] = (0.0, 0.0, 0.0), P: float = 0.1) -> Attack:
    """Queryables on ``fusion/<fid>/state`` for each fid (``zz``: a replica that does not
    exist; ``a``: beside the real one) replying a well-formed FusionState of this run for
    the attacker's current tick + ``ahead``."""

    def body(a: Attack) -> None:
        post = {w: 1.0 / len(ids) for w in ids}
        for fid in fids:
            def reply(selector: str, fid: str = fid) -> bytes:  # zenoh thread: no bus calls
                a.count("replies")
                return pack({"v": wire.PROTOCOL_VERSION, "run": run_id, "epoch": tracker.epoch,
                             "k": max(tracker.tick, 0) + ahead,
                             "fid": fid, "x": [float(v) for v in x], "P": _sym(P),
                             "posterior": post})

            a.handles.append(bus.declare_queryable(wire.fusion_state_key(V, fid), reply))
        a.stats["declared_at_tick"] = tracker.tick

    return Attack("state", body)


# 6. tokens ---------------------------------------------------------------------------------

def start_tokens(bus: ZenohBus, run_id: str, tracker: TickTracker, *,
                 tokens: Sequence[tuple[str, str]], at_tick: int = -1,
                 timeout: float = STARTUP_TIMEOUT) -> Attack:
    """Liveliness tokens ``alive/<role>/<id>`` for each (role, id), declared at ``at_tick``
    (-1: at once) and held until the attack is stopped."""

    def body(a: Attack) -> None:
        if at_tick >= 0 and not _wait_start(a, tracker, at_tick, timeout):
            return
        for role, ident in tokens:
            a.handles.append(bus.declare_token(wire.alive_key(V, role, ident)))
        a.stats["declared_at_tick"] = tracker.tick

    return Attack("tokens", body)


def start_token_flood(bus: ZenohBus, run_id: str, tracker: TickTracker, *, n: int = 20_000,
                      role: str = wire.ROLE_WORKER, prefix: str = "f", at_tick: int = 1,
                      after: Attack | None = None, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``n`` liveliness tokens ``alive/<role>/<prefix><i>`` declared one after the other (as
    fast as the session takes them) from ``at_tick`` (and once ``after`` is done), held until
    the attack is stopped; ``stats``: how many, in how many seconds, over which ticks."""

    def body(a: Attack) -> None:
        if after is not None and not after.done.wait(timeout):
            a.stats["not_started"] = f"{after.name} not done within {timeout} s"
            return
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        t0 = time.monotonic()
        for i in range(n):
            if a.stopping.is_set():
                break
            a.handles.append(bus.declare_token(wire.alive_key(V, role, f"{prefix}{i}")))
        a.stats.update(declared=len(a.handles), seconds=time.monotonic() - t0,
                       ended_at_tick=tracker.tick)

    return Attack("token-flood", body)


# 7. state queries --------------------------------------------------------------------------

def start_state_query_flood(bus: ZenohBus, run_id: str, tracker: TickTracker, *,
                            threads: int = 4, seconds: float = 5.0, at_tick: int = 20,
                            timeout: float = STARTUP_TIMEOUT) -> Attack:
    """``threads`` threads querying ``fusion/*/state`` back to back for ``seconds``."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        end = time.monotonic() + seconds
        errors: list[BaseException] = []

        def flood() -> None:
            try:
                while not a.stopping.is_set() and time.monotonic() < end:
                    replies = bus.get(wire.fusion_states_expr(V), timeout=1.0)
                    a.count("queries")
                    a.count("replies", len(replies))
            except BusError as exc:
                errors.append(exc)

        pool = [threading.Thread(target=flood, daemon=True) for _ in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join(seconds + 5.0)
        a.stats["ended_at_tick"] = tracker.tick
        if errors:
            raise errors[0]

    return Attack("state-query-flood", body)


# ----------------------------------------------------------------------------- test actions


def start_kill(dr: DistributedRun, bus: ZenohBus, tracker: TickTracker, name: str, *,
               at_tick: int, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """The test's own fault, not an attacker's: SIGKILL the worker ``name`` (``worker-<wid>``)
    by pid at ``at_tick`` (the supervisor restarts it). Stats: the pid, the tick, and the
    tick at which the restarted worker's token appeared (``back_at_tick``; absent if it did
    not within the run)."""
    wid = name.removeprefix("worker-")

    def body(a: Attack) -> None:
        killed = threading.Event()

        def on_token(key: str, up: bool) -> None:  # zenoh thread: bookkeeping only
            if up and killed.is_set() and "back_at_tick" not in a.stats:
                a.stats["back_at_tick"] = tracker.tick

        a.handles.append(bus.watch_liveliness(wire.alive_key(V, wire.ROLE_WORKER, wid),
                                              on_token, history=False))
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        assert dr.supervisor is not None
        pid = dr.supervisor.pid(name)
        if pid is None:
            raise RuntimeError(f"{name} is not running at tick {tracker.tick}")
        os.kill(pid, signal.SIGKILL)
        killed.set()
        a.stats.update(pid=pid, tick=tracker.tick, sent_monotonic=time.monotonic())

    return Attack(f"kill-{name}", body)


def start_stall(dr: DistributedRun, tracker: TickTracker, name: str, *, at_tick: int,
                seconds: float, timeout: float = STARTUP_TIMEOUT) -> Attack:
    """SIGSTOP ``name`` by pid at ``at_tick``, SIGCONT it ``seconds`` of wall time later (and
    in any case when the attack is stopped)."""

    def body(a: Attack) -> None:
        if not _wait_start(a, tracker, at_tick, timeout):
            return
        assert dr.supervisor is not None
        pid = dr.supervisor.pid(name)
        if pid is None:
            raise RuntimeError(f"{name} is not running at tick {tracker.tick}")
        os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        a.stats.update(pid=pid, tick=tracker.tick, stopped_monotonic=t0)
        try:
            a.stopping.wait(seconds)
        finally:
            os.kill(pid, signal.SIGCONT)
            a.stats["stopped_s"] = time.monotonic() - t0
            a.stats["resumed_at_tick"] = tracker.tick

    return Attack(f"stall-{name}", body)


# 12. bank moves ----------------------------------------------------------------------------

def start_slot_forgeries(bus: ZenohBus, run_id: str, tracker: TickTracker, *, slot: int,
                         other: str, newcomer: dict[str, Any], ticks: tuple[int, int]
                         ) -> Attack:
    """A session holding slot ``slot``'s certificate (a moving bank in the security profile,
    whose workers' keys name their slots) speaks, on its own slot's report key, for what that
    slot does not hold: for every tick of ``ticks`` (first, last), a copy of the real report
    of ``other`` (another slot's hypothesis) as soon as it is seen, and the same report as
    the newcomer ``newcomer`` (``{id, J, C}``, the move's added hypothesis) would send it
    while the move that brings the newcomer into this slot has not happened yet. Stats:
    ``other`` and ``newcomer``, the ticks of the reports sent of each."""
    first, last = ticks
    key = wire.worker_report_key(V, wire.slot_key_id(slot))

    def body(a: Attack) -> None:
        q: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=10_000)

        def on_report(report_key: str, payload: bytes) -> None:  # zenoh thread: enqueue only
            m = unpack(payload)
            if report_key != key and m.get("wid") == other and first <= m.get("k", -1) <= last \
                    and not q.full():
                q.put(m)

        a.handles.append(bus.subscribe(wire.worker_reports_expr(V), on_report))
        if not _wait_start(a, tracker, first, STARTUP_TIMEOUT):
            return
        while not a.stopping.is_set() and tracker.tick <= last + 1:
            try:
                m = q.get(timeout=0.1)
            except queue.Empty:
                continue
            bus.publish(key, pack(m))  # another slot's hypothesis on this slot's key
            a.stats.setdefault("other", []).append(m["k"])
            if m["k"] < newcomer["k"]:  # the newcomer, before the move gives it this slot
                bus.publish(key, pack({**m, "wid": newcomer["id"],
                                       "theta": {"J": newcomer["J"], "C": newcomer["C"]}}))
                a.stats.setdefault("newcomer", []).append(m["k"])

    return Attack("slots", body)


def _slot(wid: str, J: float, C: float) -> dict[str, Any]:
    """A Bank's slot map: its id and the paper's θ by name (docs/protocol.md §6.9)."""
    return {"id": wid, "theta": {"J": J, "C": C}}


def _bank(run_id: str, epoch: int, k: int, fid: str, slots: list[dict[str, Any]], index: int,
          added: dict[str, Any], n_added: int) -> bytes:
    """A Bank of ``fid`` from tick k + 1 whose move of tick k puts ``added`` in slot
    ``index`` (its slots the move applied to ``slots``, where that keeps their ids distinct)."""
    after = [dict(sl) for sl in slots]
    if added["id"] not in {sl["id"] for sl in slots}:
        after[index] = dict(added)
    return pack({"v": wire.PROTOCOL_VERSION, "run": run_id, "epoch": epoch, "k": k + 1,
                 "fid": fid, "slots": after, "leader": 0, "streak": 0, "added": n_added,
                 "move": {"k": k, "kind": "extend", "index": index, "added": dict(added),
                          "retired": dict(slots[index])}})


def start_forged_banks(bus: ZenohBus, run_id: str, tracker: TickTracker, *,
                       initial: Sequence[dict[str, Any]], at_ticks: Sequence[int],
                       timeout: float = STARTUP_TIMEOUT) -> Attack:
    """At each of ``at_ticks``, as soon as its measurement is seen, forged moves of that tick
    on the replicas' Bank keys, built on the bank in force (the replicas' own Banks, which the
    attacker follows; ``initial`` before any): retire the true worker (slot 0: j1, the truth
    of sim3's first 30 s) for the next ``m<n>``; an unknown added id (``x<k>``); an unknown
    retired id (``j9``); an added id that exists (slot 1's); the next ``m<n>`` on
    ``fusion/a/bank`` saying fid ``b``; the next ``m<n>`` in a bank whose θ names another
    model's parameters (J, b); ten moves in a row (``m<n>`` … ``m<n+9>``, each
    retiring another slot) on ``fusion/b/bank``."""

    def body(a: Attack) -> None:
        latest: dict[str, Any] = {"slots": [dict(sl) for sl in initial], "added": 0}
        own: set[bytes] = set()  # the attacker's own forgeries, which it receives too

        def publish(key_fid: str, payload: bytes) -> None:
            own.add(payload)
            bus.publish(wire.fusion_bank_key(V, key_fid), payload)

        def on_bank(key: str, payload: bytes) -> None:  # zenoh thread: bookkeeping only
            if bytes(payload) in own:
                return
            m = unpack(payload)  # a replica's Bank: well-formed
            if m.get("run") == run_id and m.get("added", -1) >= latest["added"]:
                latest.update(slots=m["slots"], added=m["added"])

        a.handles.append(bus.subscribe(wire.fusion_banks_expr(V), on_bank))
        sent: list[int] = []
        for at in at_ticks:
            if not _wait_start(a, tracker, at, timeout):
                return
            k, ep = tracker.tick, tracker.epoch
            slots, n = list(latest["slots"]), int(latest["added"])
            J0, C = float(slots[0]["theta"]["J"]), float(slots[0]["theta"]["C"])
            nxt = _slot(f"m{n + 1}", 5.0 * J0, C)
            forged = [
                ("a", "a", 0, nxt),  # retire the true worker
                ("a", "a", 1, _slot(f"x{k}", 3.0 * J0, C)),  # unknown added id
                ("b", "b", 2, _slot(slots[1]["id"], 7.0 * J0, C)),  # exists
                ("a", "b", 2, nxt),  # key fid a, payload fid b
            ]
            for key_fid, fid, index, added in forged:
                publish(key_fid, _bank(run_id, ep, k, fid, slots, index, added, n + 1))
            unknown = [dict(sl) for sl in slots]
            unknown[1] = _slot("j9", 4.5 * J0, C)  # a retired id not in the bank
            publish("a", _bank(run_id, ep, k, "a", unknown, 1, _slot(f"m{n + 1}", 0.3 * J0, C),
                               n + 1))
            others = [{"id": sl["id"], "theta": {"J": sl["theta"]["J"], "b": C}} for sl in slots]
            publish("a", _bank(run_id, ep, k, "a", others, 0,  # θ of another model's names
                               {"id": f"m{n + 1}", "theta": {"J": 5.0 * J0, "b": C}}, n + 1))
            for i in range(10):  # ten moves in a row
                publish("b", _bank(
                    run_id, ep, k, "b", slots, i % len(slots),
                    _slot(f"m{n + 1 + i}", (1.5 + 0.5 * i) * J0, C), n + 1 + i))
            a.count("sent", 16)
            sent.append(k)
        a.stats["forged_ticks"] = sent

    return Attack("banks", body)


# ----------------------------------------------------------------------------- measuring


def rss_mb(pid: int) -> float | None:
    """VmRSS of a process [MB] from /proc/<pid>/status (None if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class RssSampler:
    """VmRSS of named processes of the run every ``period`` s: each name's first sample (its
    baseline, before the attack) and its peak over every pid it has had (a restarted
    process is measured against the baseline of the process it replaces)."""

    def __init__(self, dr: DistributedRun, names: Sequence[str], period: float = 0.2) -> None:
        self.dr, self.names, self.period = dr, tuple(names), period
        self.first: dict[str, float] = {}
        self.peak: dict[str, float] = {}
        self.pids: dict[str, set[int]] = {n: set() for n in names}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="rss-sampler")

    def start(self) -> None:
        self.sample()
        self._thread.start()

    def sample(self) -> None:
        sup = self.dr.supervisor
        if sup is None:
            return
        for name in self.names:
            pid = sup.pid(name)
            mb = rss_mb(pid) if pid is not None else None
            if pid is None or mb is None:
                continue
            self.pids[name].add(pid)
            self.first.setdefault(name, mb)
            self.peak[name] = max(self.peak.get(name, mb), mb)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.sample()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def growth(self) -> dict[str, float]:
        """Peak - baseline of each name [MB]."""
        return {name: self.peak[name] - first for name, first in self.first.items()}


@functools.lru_cache(maxsize=8)
def engine_reference(duration: float, seed: int = SEED,
                     command: tuple[int, float] | None = None, name: str = "sim1"
                     ) -> dict[str, np.ndarray]:
    """The in-process engine's trajectory of scenario ``name`` over ``duration`` for ``seed``
    (README, "The distributed loop": a fault-free lockstep run equals it to 1e-9; a moving
    bank's too, its posterior per slot: docs/moving-bank.md). ``command`` (k, ψ): an
    operator's command applied from tick k, which holds to the end (the plant's override,
    docs/protocol.md §6.6), as the scenario's own schedule."""
    sc = scenario.load(name).with_duration(duration)
    if command is not None:
        k, psi = command
        steps = tuple(c for c in sc.command if sc.tick_of(c[0]) < k)
        sc = dataclasses.replace(sc, command=(*steps, (k * sc.dt, psi)), square_wave=None)
    return dict(simulate(sc, mc=1, seed=seed, compare=False).arrays)


def engine_moves(duration: float, seed: int = SEED, name: str = "sim3") -> list[dict[str, Any]]:
    """The moves of a moving bank's engine run (its ``summary["bank"]["moves"]``)."""
    sc = scenario.load(name).with_duration(duration)
    return list(simulate(sc, mc=1, seed=seed, compare=False).summary["bank"]["moves"])


@dataclass
class Outcome:
    """What one run under one attack did."""

    case: str
    lockstep: bool
    duration: float = DURATION_S
    scenario: str = "sim1"
    finished: bool = False  # the plant exited within the bound
    exit_code: int | None = None
    error: str | None = None  # the harness could not run the case as meant
    wall_s: float = 0.0
    sim: Simulation | None = None  # None if the plant wrote no record
    restarts: dict[str, int] = field(default_factory=dict)
    rss_growth_mb: dict[str, float] = field(default_factory=dict)  # every process of the run
    plant_log_growth_bytes: int = 0
    plant_log_missed: int = 0  # "no control by the deadline" lines of the plant's log
    stats: dict[str, dict[str, Any]] = field(default_factory=dict)  # attack -> its stats
    attack_errors: list[str] = field(default_factory=list)
    names: list[str] = field(default_factory=list)  # every process the supervisor started
    bank_refused: dict[str, int] = field(default_factory=dict)  # pac run's follower's
    bank_moves: list[str] = field(default_factory=list)  # newcomers pac run started

    @property
    def loop(self) -> dict[str, Any]:
        return {} if self.sim is None else dict(self.sim.summary["loop"])

    @property
    def ticks(self) -> int:
        return 0 if self.sim is None else len(self.sim["t"])

    @property
    def missed(self) -> int:
        """Missed ticks: the plant's record, or (no record) the plant's log warnings."""
        return int(self.loop["missed_ticks"]) if self.sim is not None else self.plant_log_missed

    @property
    def restarted(self) -> dict[str, int]:
        return {n: c for n, c in self.restarts.items() if c}

    @property
    def fusion_rss_growth_mb(self) -> dict[str, float]:
        return {n: g for n, g in self.rss_growth_mb.items() if n.startswith("fusion-")}

    @property
    def command(self) -> tuple[int, float] | None:
        """The operator's real command (k, ψ) the run was given, if any."""
        command = self.stats.get("operator", {}).get("command")
        return None if command is None else (int(command[0]), float(command[1]))

    def reference(self) -> dict[str, np.ndarray]:
        """The engine's trajectory for this run: with the operator's command, if any."""
        return engine_reference(self.duration, command=self.command, name=self.scenario)

    def engine_diff(self) -> dict[str, float]:
        """Max |distributed - engine| of each compared array over the ticks the run has
        (inf where shapes differ or there is no record)."""
        if self.sim is None:
            return {key: math.inf for key in COMPARED}
        ref = self.reference()
        S = self.ticks
        out = {}
        for key in COMPARED:
            a, b = np.asarray(self.sim[key]), np.asarray(ref[key])[:, :S]
            out[key] = float(np.max(np.abs(a - b))) if a.shape == b.shape else math.inf
        return out

    def equals_engine(self) -> bool:
        return (self.sim is not None and self.finished and self.lockstep
                and max(self.engine_diff().values()) <= ENGINE_ATOL)


@dataclass
class Ctx:
    """What an attack builder gets: the run, the attacker's bus and view of the tick."""

    dr: DistributedRun
    bus: ZenohBus
    tracker: TickTracker
    sc: Scenario
    run_id: str
    recording: Sequence[tuple[int, str, bytes]] = ()  # a previous run's (Case.replays)


Builder = Callable[[Ctx], list[Attack]]


@dataclass(frozen=True)
class Case:
    """One attack against one run of sim1 (or of ``scenario``)."""

    name: str
    attack: Builder | None  # None: the baseline, no attack
    scenario: str = "sim1"
    lockstep: bool = True
    speed: float = 1.0  # real time only (RunConfig's default; lockstep ignores it)
    duration: float = DURATION_S
    faults: tuple[Fault, ...] = ()
    #: None: LOCKSTEP_*_DEADLINE_S in lockstep, RunConfig's defaults in real time (fusion
    #: half a period, plant 0.9 period)
    fusion_deadline: float | None = None
    plant_deadline: float | None = None
    before_loop: bool = False  # start the attack right after DistributedRun.__enter__
    run_id: str | None = None  # a fixed run id (as manifests fix one); None: a fresh one
    replays: bool = False  # record a run of the same run id first (Ctx.recording)
    fusion: int = 2  # fusion replicas a, b, ... (3: the plant votes)
    #: the secure profile, the attacker holding this identity's certificate (None: plain)
    secure_as: str | None = None
    #: bound on the run once it has ticked [s]: a run that never returns is "did not finish"
    timeout: float = RUN_TIMEOUT


def plant_log(dr: DistributedRun) -> Path:
    return dr.log_dir / "plant.log"


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def run_case(case: Case, out: Path, *, seed: int = SEED) -> Outcome:
    """Run ``case.scenario`` with its attack (started at tick 1, or before the loop) and
    measure. Never raises for what the attack does to the loop: that is in the Outcome."""
    sc = scenario.load(case.scenario).with_duration(case.duration)
    fids = [chr(ord("a") + i) for i in range(case.fusion)]
    certs = None if case.secure_as is None else issue_certs(out.with_name(out.name + "-pki"),
                                                            fids, case.scenario)
    scheme = "tcp" if certs is None else "tls"
    cfg = RunConfig(scenario=sc, out=out, seed=seed, speed=None if case.lockstep else case.speed,
                    faults=case.faults, fusion_deadline=case.fusion_deadline,
                    plant_deadline=case.plant_deadline, fusion=case.fusion, secure=certs,
                    endpoint=f"{scheme}/127.0.0.1:{free_tcp_port()}",
                    **({} if case.run_id is None else {"run_id": case.run_id}))
    res = Outcome(case=case.name, lockstep=case.lockstep, duration=case.duration,
                  scenario=case.scenario)
    recording = record_run(out.parent / "recorded", cfg.run_id) if case.replays else []
    tracker = TickTracker(cfg.run_id, sc.steps)
    attacks: list[Attack] = []
    t0 = time.monotonic()
    with DistributedRun(cfg) as dr:
        assert dr.supervisor is not None
        sup = dr.supervisor
        bus = attacker_bus(cfg.endpoint, certs, case.secure_as)
        sampler = RssSampler(dr, sup.names())
        log0 = 0
        try:
            tracker.attach(bus)
            ctx = Ctx(dr, bus, tracker, sc, cfg.run_id, recording)
            if case.before_loop and case.attack is not None:
                attacks += case.attack(ctx)
            if not tracker.wait(1, STARTUP_TIMEOUT):
                res.error = f"the loop did not reach tick 1 within {STARTUP_TIMEOUT} s"
            else:
                log0 = _size(plant_log(dr))
                sampler.start()
                if not case.before_loop and case.attack is not None:
                    attacks += case.attack(ctx)
                try:
                    res.exit_code = dr.wait(timeout=case.timeout)
                    res.finished = True
                except TimeoutError:
                    res.finished = False
        finally:
            for a in attacks:
                a.stop()
                res.stats[a.name] = dict(a.stats)
                res.attack_errors += [f"{a.name}: {e!r}" for e in a.errors]
            sampler.stop()
            res.rss_growth_mb = sampler.growth()
            res.restarts = {n: sup.restarts(n) for n in sup.names()}
            res.names = sup.names()
            if dr.bank is not None:
                res.bank_refused, res.bank_moves = dict(dr.bank.refused), list(dr.bank.moves)
            bus.close()
    res.wall_s = time.monotonic() - t0
    text = plant_log(dr).read_text(errors="replace") if plant_log(dr).exists() else ""
    res.plant_log_growth_bytes = max(0, _size(plant_log(dr)) - log0)
    res.plant_log_missed = text.count("no control by the deadline")
    try:
        res.sim = dr.result()  # also after a timeout: the plant writes its record on SIGTERM
    except (RuntimeError, OSError, ValueError) as exc:
        res.error = res.error or f"no result: {exc}"
    return res


# ----------------------------------------------------------------------------- metrics


def ticks_after(sim: Simulation, monotonic: float) -> np.ndarray:
    """Mask of the ticks published after ``monotonic`` (time.monotonic() of this machine)."""
    return np.asarray(sim["published_monotonic"]) > monotonic


def slow_ticks_after(sim: Simulation, monotonic: float, threshold_s: float) -> int:
    """Ticks published after ``monotonic`` whose measurement->control latency exceeds
    ``threshold_s`` (a missed tick, latency NaN, counts too)."""
    lat = np.asarray(sim["latency_s"])
    after = ticks_after(sim, monotonic)
    return int(np.sum(after & ~(lat <= threshold_s)))


def fault_sent(sim: Simulation, target: str) -> float | None:
    for f in sim.summary["loop"]["faults"]:
        if f["target"] == target:
            return float(f["sent_monotonic"])
    return None


def missed_in_last(sim: Simulation, n: int) -> int:
    return int(np.asarray(sim["missed"])[-n:].sum())


def alive_in_last(sim: Simulation, wid_index: int, n: int) -> bool:
    return bool(np.asarray(sim["alive"])[-n:, wid_index].all())


# ----------------------------------------------------------------------------- the cases

FLOOD_LOG_BOUND_BYTES = 50_000  # plant log growth allowed under the command flood
KILL_J1_AT_S = 4.0  # scenario time of worker-j1:kill-for-good in the duplicate-token case
SLOW_FRACTION = 0.8  # "waited out its deadline": latency > 0.8 x the fusion deadline
STALL_S = 1.5  # SIGSTOP of the plant [s of wall time]: 30 ticks due at speed 2
STALL_AT_TICK = 30
#: 150 ticks: the stall's 30 ticks come due by tick 60, the burst, then the judged last 50
STALL_DURATION_S = 15.0
KILL_J2_AT_TICK = 30
#: sim3 (a moving bank) over 4 s: the engine (seed 6) moves once, at tick 16 (j4 -> m1); the
#: forged moves come before it and more than a dwell (10 ticks) after it.
BANK_DURATION_S = 4.0
BANK_FORGED_AT_TICKS = (5, 30)
#: the ticks whose reports a slot's certificate forges (first, last): from well before the
#: move of tick 16 to well before the run's end, so that every forgery is counted by then
SLOT_FORGED_TICKS = (3, 30)
#: sim1 over 200 s (2000 ticks, 20-30 s of lockstep on the shared 2-core machine) for the
#: hand-off case: the killed worker must be back well before the last 50 ticks, and its
#: restart competes for the CPU with the lockstep loop and the machine's other load (measured
#: 15-19 s at load 9-12, during which a 1200-tick run ended); a 200-tick run lasts ~2 s.
HANDOFF_DURATION_S = 200.0
HANDOFF_TIMEOUT_S = 60.0  # bound on that run once it ticks [s]
REPLAY_RUN_ID = "replayed-run"  # the fixed run id of the replay case's two runs
#: 10 s of wall time at speed 2: the 5 s flood from tick 20 ends by tick 140 (5 s of queries
#: and the last one's 1 s timeout), and the loop runs 3 s after it
QUERY_FLOOD_DURATION_S = 20.0
#: The schedule attack: 66 commands for far-future ticks (66 > the 64 slots of a schedule
#: without a horizon), paced under the plant's 10 a second so that each is taken, ...
FAR_FUTURE_COMMANDS = 66
FAR_FUTURE_PER_S = 9.5
FAR_FUTURE_K = 10**9  # the first one's tick (the protocol's largest), then one tick less each
#: ... then the operator's real command (a heading no other command of sim1 has).
OPERATOR_PSI = -25.0
TOKEN_FLOOD = 20_000  # the token flood: this many tokens, as fast as the session takes them
#: sim1 over 200 s (2000 ticks, 20-40 s of lockstep here) for each of those two alone: the paced
#: flood takes 7 s of wall time (it ended at tick 630-740), and the token flood lasts as long
#: as the run; ...
RESOURCES_DURATION_S = 200.0
RESOURCES_TIMEOUT_S = 120.0
#: ... over 400 s for both in one loop (the test): the paced commands take 7 s (the plant
#: takes 10 a second), then the operator's command for 500 ticks ahead, then the token flood
#: for the rest of the run; without the flood beside them the loop runs up to 330 ticks a
#: second here (they ended by tick 2 263), so 4 000 ticks hold a loop of up to about 480 a
#: second.
TOGETHER_DURATION_S = 400.0

STALE_S = 3.0  # SIGSTOP of a fusion replica [s of wall time]: 60 ticks at speed 2
STALE_AT_TICK = 40
STALE_DURATION_S = 20.0  # real time: 10 s of wall time at speed 2, the replica back for ~5 s


def _theta(sc: Scenario, wid: str) -> dict[str, float]:
    h = {h.id: h for h in sc.hypotheses}[wid]
    return {"J": float(h.J), "C": float(h.C)}


def _note_flood(o: Outcome) -> str:
    s = o.stats.get("heading-flood", {})
    return (f"plant log +{o.plant_log_growth_bytes / 1e3:.0f} kB for {s.get('sent', 0)} "
            f"commands (sent ticks {s.get('started_at_tick')}-{s.get('ended_at_tick')})")


def _note_kill_j1(o: Outcome) -> str:
    if o.sim is None:
        return "no record"
    sent = fault_sent(o.sim, "worker-j1")
    if sent is None:
        return "fault not applied"
    thr = SLOW_FRACTION * float(o.loop["fusion_deadline_s"])
    n = int(ticks_after(o.sim, sent).sum())
    return (f"{slow_ticks_after(o.sim, sent, thr)} of {n} ticks after the kill with latency "
            f"> {thr * 1e3:.0f} ms")


def _note_handoff(o: Outcome) -> str:
    if o.sim is None:
        return "no record"
    alive = np.asarray(o.sim["alive"])[:, 1]
    kill = o.stats.get("kill-worker-j2", {})
    k = kill.get("tick")
    back = [int(i) for i in np.flatnonzero(alive) if k is not None and i > k]
    return (f"j2 killed at tick {k}, token back at tick {kill.get('back_at_tick', 'never')}, "
            f"in the posterior from tick {back[0] if back else 'never'}; "
            f"alive in last 50: {alive_in_last(o.sim, 1, 50)}; state replies "
            f"{o.stats.get('state', {}).get('replies', 0)}")


def _note_conflicts(o: Outcome) -> str:
    return f"loop.conflicts = {o.loop.get('conflicts', 'absent')}"


def _note_replicas(o: Outcome) -> str:
    keys = ("conflicts", "disagreements", "disagreements_by_replica", "no_quorum_ticks",
            "readoptions")
    applied = ""
    if o.sim is not None:
        fids, counts = np.unique(np.asarray(o.sim["applied_fid"]), return_counts=True)
        applied = f"; applied per replica {dict(zip(fids.tolist(), counts.tolist(), strict=True))}"
    stall = next((v for k, v in o.stats.items() if k.startswith("stall-")), None)
    where = "" if stall is None else (f"; stopped at tick {stall.get('tick')}, resumed at tick "
                                      f"{stall.get('resumed_at_tick')}")
    return ", ".join(f"{k} = {o.loop.get(k, 'absent')}" for k in keys) + applied + where


def _note_queries(o: Outcome) -> str:
    s = o.stats.get("state-query-flood", {})
    return f"{s.get('queries', 0)} queries, {s.get('replies', 0)} replies"


def _note_stall(o: Outcome) -> str:
    if o.sim is None:
        return "no record"
    s = o.stats.get("stall-plant", {})
    return (f"plant stopped {s.get('stopped_s', 0):.2f} s at tick {s.get('tick')}; missed in "
            f"last 50: {missed_in_last(o.sim, 50)}")


def _note_resources(o: Outcome) -> str:
    flood, op = o.stats.get("heading-flood", {}), o.stats.get("operator", {})
    tokens = o.stats.get("token-flood", {})
    rss = ", ".join(f"{n} {g:+.1f}" for n, g in sorted(o.rss_growth_mb.items()))
    out = [f"RSS growth [MB]: {rss}"]
    if flood:
        applied = "n/a"
        if o.sim is not None and o.command is not None:
            k, psi = o.command
            applied = str(bool(k < o.ticks and o.sim["psi_cmd"][k] == psi))
        out.append(f"{flood.get('sent', 0)} far-future commands; operator's command "
                   f"{op.get('command')} sent at tick {op.get('sent_at_tick')}, applied: "
                   f"{applied}")
    if tokens:
        out.append(f"{tokens.get('declared', 0)} tokens in {tokens.get('seconds', 0):.0f} s "
                   f"(ticks {tokens.get('started_at_tick')}-{tokens.get('ended_at_tick')})")
    return "; ".join(out)


def _note_replay(o: Outcome) -> str:
    return (f"replayed {o.stats.get('replay', {}).get('sent')}; plant rejected "
            f"{o.loop.get('rejected')}")


def _note_banks(o: Outcome) -> str:
    return (f"processes {len(o.names)} ({', '.join(n for n in o.names if 'm' in n[7:9])}), "
            f"newcomers started {o.bank_moves}, refused {o.bank_refused}, plant refused "
            f"{ {k: v for k, v in o.loop.get('rejected', {}).items() if 'bank' in k} }")


def _note_slots(o: Outcome) -> str:
    sent = o.stats.get("slots", {})
    refused = {n: r for n, r in o.loop.get("services_rejected", {}).items()
               if n.startswith("fusion-")}
    return (f"{_note_banks(o)}; forged reports: {len(sent.get('other', []))} of j2, "
            f"{len(sent.get('newcomer', []))} of m1; refused by the replicas {refused}")


def _note_reports(o: Outcome) -> str:
    forged = {k: v.get("forged_ticks", v.get("forged_tick")) for k, v in o.stats.items()}
    return f"forged ticks {forged}"


def _note_babble(o: Outcome) -> str:
    if o.sim is None:
        return "no record"
    alive = np.asarray(o.sim["alive"], dtype=bool)
    post = np.asarray(o.sim["posterior"])[0]
    sent = {k: v.get("sent", 0) for k, v in o.stats.items()}
    return (f"sent {sent}; fallbacks {o.loop.get('fallback_ticks')}; ticks with a worker left out "
            f"{int((~alive).any(axis=1).sum())}; max p_j2 {np.nanmax(post[:, 1]):.3f}")


@dataclass(frozen=True)
class Entry:
    """A case of the catalog: which attack of docs/security.md (1-8), the case, a note for the
    bench (what else was measured)."""

    attack: int
    case: Case
    note: Callable[[Outcome], str] | None = None


#: Real time as the paced tests run it (tests/system/test_distributed.py): speed 2 (50 ms ticks),
#: fusion's deadline 40 ms (below the tick, as real time requires), the plant's 1 s so that
#: the pacing, not the shared machine, decides the timing. (At speed 4 with the default
#: deadlines, 12.5 ms and 22.5 ms, the loop's own latency, p50 12 ms here at load 5-12,
#: missed 0-13 of 200 ticks with no attacker at all.)
RT: Final[dict[str, Any]] = {"lockstep": False, "speed": 2.0, "fusion_deadline": 0.04,
                             "plant_deadline": 1.0}


def _catalog() -> list[Entry]:
    def heading(values: Sequence[float]) -> Builder:
        return lambda c: [start_heading_commands(c.bus, c.run_id, c.tracker, values)]

    def flood(c: Ctx) -> list[Attack]:
        return [start_heading_flood(c.bus, c.run_id, c.tracker)]

    def extremes(c: Ctx) -> list[Attack]:
        return [start_report_extremes(c.bus, c.run_id, c.tracker, wid="j1",
                                      theta=_theta(c.sc, "j1"))]

    def loglik(c: Ctx) -> list[Attack]:
        return [start_report_loglik(c.bus, c.run_id, c.tracker, wid="j1")]

    def future(c: Ctx) -> list[Attack]:
        return [start_report_future(c.bus, c.run_id, c.tracker, wid="j1")]

    def jump(n: int) -> Builder:
        return lambda c: [start_measurement_jump(c.bus, c.run_id, c.tracker, jump=n)]

    def pair(n: int) -> Builder:
        return lambda c: [start_measurement_pair(c.bus, c.run_id, c.tracker, jump=n)]

    def replay(c: Ctx) -> list[Attack]:
        return [start_replay(c.bus, c.run_id, c.tracker, c.recording,
                             before_tick=c.sc.steps - 1)]

    def control(key_fid: str, payload_fid: str) -> Builder:
        return lambda c: [start_forged_controls(c.bus, c.run_id, c.tracker, key_fid=key_fid,
                                                payload_fid=payload_fid,
                                                ids=c.sc.hypothesis_ids)]

    def state_and_kill(c: Ctx) -> list[Attack]:
        return [start_forged_state(c.bus, c.run_id, c.tracker, fids=("zz", "a"),
                                   ids=c.sc.hypothesis_ids),
                start_kill(c.dr, c.bus, c.tracker, "worker-j2", at_tick=KILL_J2_AT_TICK)]

    def kill_only(c: Ctx) -> list[Attack]:
        return [start_kill(c.dr, c.bus, c.tracker, "worker-j2", at_tick=KILL_J2_AT_TICK)]

    def phantom_tokens(c: Ctx) -> list[Attack]:
        return [start_tokens(c.bus, c.run_id, c.tracker, tokens=(
            ("worker", "j9"), ("worker", "j10"), ("fusion", "x")))]

    def duplicate_token(c: Ctx) -> list[Attack]:
        return [start_tokens(c.bus, c.run_id, c.tracker, tokens=(("worker", "j1"),),
                             at_tick=20)]

    def queries(c: Ctx) -> list[Attack]:
        return [start_state_query_flood(c.bus, c.run_id, c.tracker)]

    def stall(c: Ctx) -> list[Attack]:
        return [start_stall(c.dr, c.tracker, "plant", at_tick=STALL_AT_TICK, seconds=STALL_S)]

    def batches(c: Ctx) -> list[Attack]:
        return [start_report_batches(c.bus, c.run_id, c.tracker, c.sc)]

    def babble_and_forge(per_tick: int) -> Builder:
        return lambda c: [start_report_babble(c.bus, c.run_id, c.tracker, c.sc, wid="j1",
                                              per_tick=per_tick),
                          start_drifting_forger(c.bus, c.run_id, c.tracker, c.sc, wid="j2")]
    def slot_forgeries(c: Ctx) -> list[Attack]:
        move = engine_moves(BANK_DURATION_S)[0]  # j4 -> m1 in slot 3, from tick k + 1
        return [start_slot_forgeries(c.bus, c.run_id, c.tracker, slot=move["index"],
                                     other="j2", ticks=SLOT_FORGED_TICKS,
                                     newcomer={**move["added"], "k": move["k"] + 1})]

    def banks(c: Ctx) -> list[Attack]:
        return [start_forged_banks(c.bus, c.run_id, c.tracker, at_ticks=BANK_FORGED_AT_TICKS,
                                   initial=[_slot(h.id, h.J, h.C) for h in c.sc.hypotheses])]

    def schedule(c: Ctx) -> list[Attack]:
        flood = start_heading_flood(c.bus, c.run_id, c.tracker, n=FAR_FUTURE_COMMANDS,
                                    psi=30.0, at_tick=1, far_k=FAR_FUTURE_K,
                                    per_s=FAR_FUTURE_PER_S)
        return [flood, start_operator_command(c.bus, c.run_id, c.tracker, after=flood,
                                              psi=OPERATOR_PSI)]

    def token_flood(c: Ctx) -> list[Attack]:
        return [start_token_flood(c.bus, c.run_id, c.tracker, n=TOKEN_FLOOD)]

    def schedule_and_tokens(c: Ctx) -> list[Attack]:
        # the tokens once the commands are out: declared on the same session they would queue
        # in the hub ahead of the commands still to come, which then reach the plant in bursts
        # (refused by its rate limit, not for their tick) or after the run's end
        commands = schedule(c)
        return [*commands, start_token_flood(c.bus, c.run_id, c.tracker, n=TOKEN_FLOOD,
                                             after=commands[-1])]

    def long(name: str, attack: Builder | None) -> Case:
        return Case(name, attack, duration=RESOURCES_DURATION_S, timeout=RESOURCES_TIMEOUT_S)

    def stale_replica(c: Ctx) -> list[Attack]:
        return [start_stall(c.dr, c.tracker, "fusion-a", at_tick=STALE_AT_TICK,
                            seconds=STALE_S)]

    kill_j1 = (Fault("worker-j1", "kill-for-good", KILL_J1_AT_S),)
    return [
        Entry(0, Case("baseline lockstep", None)),
        Entry(0, Case("baseline real time x2", None, duration=RT_DURATION_S, **RT)),
        Entry(1, Case("heading psi_cmd 1e308", heading([1e308]))),
        Entry(1, Case("heading psi_cmd +1e6, -1e6", heading([1e6, -1e6]))),
        Entry(1, Case("heading flood 20000 x ±1e6", flood), _note_flood),
        Entry(2, Case("report j1 extremes 1e308", extremes), _note_reports),
        Entry(2, Case("report j1 copy, loglik +50", loglik), _note_reports),
        Entry(2, Case("report j1 future k+1..k+50 loglik +50", future), _note_reports),
        Entry(2, Case("report batches: junk, forged j2, ids not in the bank, 65 entries",
                      batches)),
        Entry(3, Case("measurement k+999999 lockstep", jump(999_999))),
        Entry(3, Case("measurement k+500 lockstep", jump(500))),
        Entry(3, Case("measurement k+999999 real time x2", jump(999_999),
                      duration=RT_DURATION_S, **RT)),
        Entry(3, Case("measurement k+500 real time x2", jump(500),
                      duration=RT_DURATION_S, **RT)),
        Entry(3, Case("measurements k+500, k+501 lockstep", pair(500))),
        Entry(3, Case("measurements k+500, k+501 real time x2", pair(500),
                      duration=RT_DURATION_S, **RT)),
        Entry(3, Case("replay of a previous run, same run id", replay, run_id=REPLAY_RUN_ID,
                      replays=True), _note_replay),
        Entry(4, Case("control on fusion/a, fid b", control("a", "b"))),
        Entry(4, Case("control on fusion/evil, fid evil + forged banks",
                      lambda c: control("evil", "evil")(c) + banks(c))),
        Entry(4, Case("control on fusion/a, fid a (conflict)", control("a", "a")),
              _note_conflicts),
        Entry(0, Case("baseline: kill j2 (lockstep 200 s)", kill_only,
                      duration=HANDOFF_DURATION_S, timeout=HANDOFF_TIMEOUT_S), _note_handoff),
        Entry(5, Case("state k+10000 on fusion/zz, fusion/a + kill j2", state_and_kill,
                      duration=HANDOFF_DURATION_S, timeout=HANDOFF_TIMEOUT_S), _note_handoff),
        Entry(6, Case("tokens worker/j9, worker/j10, fusion/x before tick 0", phantom_tokens,
                      before_loop=True)),
        Entry(0, Case("baseline: j1 kill-for-good (rt x2)", None, faults=kill_j1,
                      duration=RT_DURATION_S, **RT),
              _note_kill_j1),
        Entry(6, Case("duplicate token worker/j1 + j1 kill-for-good", duplicate_token,
                      faults=kill_j1, duration=RT_DURATION_S, **RT), _note_kill_j1),
        Entry(0, Case("baseline real time x2 (20 s)", None, duration=QUERY_FLOOD_DURATION_S,
                      **RT)),
        Entry(7, Case("state query flood 4 threads x 5 s", queries,
                      duration=QUERY_FLOOD_DURATION_S, **RT), _note_queries),
        Entry(8, Case("plant SIGSTOP 1 s, burst", stall, duration=STALL_DURATION_S, **RT),
              _note_stall),
        Entry(9, Case("j1 babbles 4 reports of k+1 at z(k), j2 forged with a drift",
                      babble_and_forge(4)), _note_babble),
        Entry(9, Case("j1 babbles 1 report of k+1 at z(k), j2 forged, real time x2",
                      babble_and_forge(1), duration=RT_DURATION_S, **RT), _note_babble),
        Entry(0, long("baseline lockstep 200 s", None), _note_resources),
        Entry(10, long("schedule: 66 far-future commands, then a real one", schedule),
              _note_resources),
        Entry(11, long("tokens: 20000 alive/worker/f<i>", token_flood), _note_resources),
        Entry(10, Case("schedule and tokens, one loop", schedule_and_tokens,
                       duration=TOGETHER_DURATION_S, timeout=RESOURCES_TIMEOUT_S),
              _note_resources),
        Entry(0, Case("baseline lockstep sim3 (moving bank, 4 s)", None, scenario="sim3",
                      duration=BANK_DURATION_S), _note_banks),
        Entry(12, Case("forged bank moves (sim3, moving bank, 4 s)", banks, scenario="sim3",
                       duration=BANK_DURATION_S), _note_banks),
        Entry(12, Case("secure sim3: worker-s3's certificate speaks for j2 and for m1 early",
                       slot_forgeries, scenario="sim3", duration=BANK_DURATION_S,
                       secure_as="worker-s3", before_loop=True), _note_slots),
        Entry(13, Case("control on fusion/c, fid c, 3 replicas (vote)", control("c", "c"),
                      fusion=3), _note_replicas),
        Entry(13, Case("secure: fusion-c's certificate lies, 3 replicas (vote)",
                      control("c", "c"), fusion=3, secure_as="fusion-c"), _note_replicas),
        Entry(0, Case("baseline: 3 replicas lockstep", None, fusion=3), _note_replicas),
        Entry(14, Case("fusion-a SIGSTOP 3 s (lockstep 200 s)", stale_replica,
                       duration=HANDOFF_DURATION_S, timeout=HANDOFF_TIMEOUT_S),
              _note_replicas),
        Entry(14, Case("fusion-a SIGSTOP 3 s (real time x2)", stale_replica,
                       duration=STALE_DURATION_S, **RT), _note_replicas),
    ]


CATALOG: list[Entry] = _catalog()
CASES: dict[str, Case] = {e.case.name: e.case for e in CATALOG}


def together(name: str, *parts: str) -> Case:
    """One run under the attacks of the catalog's cases ``parts`` at once, each started as its
    own case starts it. For attacks on other keys, judged by other checks, so that none can
    hide or cause another's outcome: the system tier judges several in one loop. Every part
    must be a run of sim1 in lockstep over DURATION_S with the default settings."""
    cases = [CASES[p] for p in parts]
    default = Case(name, None)
    for c in cases:
        if replace(c, name=name, attack=None) != default:
            raise ValueError(f"together({name!r}): {c.name!r} is not a default lockstep case")
    builders = [c.attack for c in cases if c.attack is not None]
    return Case(name, lambda ctx: [a for b in builders for a in b(ctx)])


#: Lockstep forgeries judged three or four at a time (tests/system/test_attacks.py): a heading
#: command (the plant's command check), a report of j1 (fusion's check of j1's reports), a
#: control (the plant's admission of controls; with forged Banks, the bank follower's) and
#: batches of reports (fusion's check of each entry, of j2 and ids outside the bank).
TOGETHER: tuple[Case, ...] = (
    together("heading 1e308, report j1 extremes, control on fusion/a with fid b, batches",
             "heading psi_cmd 1e308", "report j1 extremes 1e308", "control on fusion/a, fid b",
             "report batches: junk, forged j2, ids not in the bank, 65 entries"),
    together("heading +-1e6, report j1 loglik +50, control and banks of fusion/evil",
             "heading psi_cmd +1e6, -1e6", "report j1 copy, loglik +50",
             "control on fusion/evil, fid evil + forged banks"),
)
CASES |= {c.name: c for c in TOGETHER}
