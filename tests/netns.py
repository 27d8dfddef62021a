"""Several hosts on one machine: Linux network namespaces joined by a bridge
(docs/architecture.md §7, docs/deploy.md §1), for the multi-host tests (tests/system/test_netns.py).

:class:`Testbed` makes one namespace per host plus one holding a Linux bridge, so that nothing
touches the machine's own network::

    <prefix>-br      br0 (bridge) with ports b-<host>, one per host
    <prefix>-<host>  pac0 (veth, peer of b-<host>) with the host's address/24, and lo

Every namespace (hence every veth) it made is deleted on close, also after a failure; the
processes started in them must be ended first (a namespace lives as long as a process in it).

Faults on one host's link, all applied in the namespaces only:

* :meth:`Testbed.set_link` — ``ip link set ... down|up`` on the host's side (``pac0``) or on the
  bridge side (``b-<host>``);
* :meth:`Testbed.drop_all` — a qdisc that drops every packet both ways while the link stays up:
  ``tc qdisc ... netem loss 100%`` where the kernel has ``sch_netem``, else ``pfifo limit 0``
  (a FIFO of length 0: every packet is dropped on enqueue, the same observable effect);
* :meth:`Testbed.impair` — delay and random loss on the host's egress: ``tc qdisc ... netem
  delay D loss P%`` where the kernel has ``sch_netem``; otherwise a userspace emulator
  (``python tests/netns.py relay``, see :func:`relay_main`) is put in the host's path on the
  bridge side for the time of the impairment. Some kernels (this project's CI VM among them)
  ship without ``sch_netem`` and cannot load modules.

The same file is also the program of two helper processes, run inside a namespace with
``ip netns exec``: ``observe`` (a passive observer of the loop: an MCAP recording through
:class:`pac.observe.recording.RecordingWriter` and a live JSON-lines event stream for the tests'
bounded waits) and ``relay`` (the emulator). Only the standard library is imported at module
level, so that the relay starts fast.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import random
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Final

IP: Final[str] = shutil.which("ip") or "ip"
TC: Final[str] = shutil.which("tc") or "tc"
HOST_DEV: Final = "pac0"  # the host's interface inside its namespace
BRIDGE: Final = "br0"
PREFIX_LEN: Final = 24
CMD_TIMEOUT: Final = 15.0
HERE: Final = Path(__file__).resolve()
#: deploy/orphan_guard.py: a helper process dies with the test process, even on SIGKILL
ORPHAN_GUARD: Final = HERE.parents[1] / "deploy" / "orphan_guard.py"


class NetnsError(RuntimeError):
    """An ``ip``/``tc`` command failed; the message has the command and its stderr."""


def sh(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run one ``ip``/``tc`` command (bounded), raising :class:`NetnsError` on failure."""
    try:
        cp = subprocess.run(argv, capture_output=True, text=True, timeout=CMD_TIMEOUT,
                            stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsError(f"{' '.join(argv)}: {exc}") from None
    if check and cp.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: exit {cp.returncode}: {cp.stderr.strip()}")
    return cp


# --------------------------------------------------------------------------- capabilities


def unavailable() -> str | None:
    """Why namespace tests cannot run here (None if they can): Linux, root, ``ip`` and ``tc``
    (Debian package iproute2), and a kernel that makes namespaces, bridges and veths."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "`ip`/`tc` not found: install the Debian package iproute2"
    probe = f"pac-probe-{os.getpid()}"
    try:
        sh(IP, "netns", "add", probe)
    except NetnsError as exc:
        return f"cannot create a network namespace: {exc}"
    try:
        sh(IP, "-n", probe, "link", "add", "probe-br", "type", "bridge")
        sh(IP, "-n", probe, "link", "add", "probe-a", "type", "veth", "peer", "name", "probe-b")
    except NetnsError as exc:
        return f"the kernel cannot make a bridge or a veth pair: {exc}"
    finally:
        sh(IP, "netns", "del", probe, check=False)
    return None


def netem_available() -> bool:
    """True if the kernel has the ``netem`` qdisc (probed on a scratch namespace's lo)."""
    if unavailable() is not None:
        return False
    probe = f"pac-probe-netem-{os.getpid()}"
    try:
        sh(IP, "netns", "add", probe)
    except NetnsError:
        return False
    try:
        return sh(TC, "-n", probe, "qdisc", "add", "dev", "lo", "root", "netem", "delay",
                  "1ms", check=False).returncode == 0
    finally:
        sh(IP, "netns", "del", probe, check=False)


# --------------------------------------------------------------------------- the testbed


@dataclass(frozen=True)
class Host:
    """One emulated machine: its namespace, address and the two ends of its link."""

    name: str
    address: str
    ns: str
    dev: str = HOST_DEV
    port: str = ""  # bridge-side veth, b-<name>

    def exec_argv(self, argv: Sequence[str]) -> list[str]:
        """``ip netns exec <ns> argv...`` behind the orphan guard (both exec: the pid is
        argv's, and it gets SIGKILL if this process dies without stopping it)."""
        return guarded(self.ns, argv)


def guarded(ns: str, argv: Sequence[str]) -> list[str]:
    """The command line running ``argv`` in namespace ``ns``, tied to this process's life."""
    return [sys.executable, "-S", str(ORPHAN_GUARD), "--ppid", str(os.getpid()), "--",
            IP, "netns", "exec", ns, *argv]


def _listed() -> list[str]:
    """Names of the namespaces ``ip netns list`` shows (first word of each line)."""
    return [line.split()[0] for line in sh(IP, "netns", "list", check=False)
            .stdout.splitlines() if line.strip()]


def remove_stale(names: Sequence[str]) -> list[str]:
    """Delete namespaces ``pac-<pid>-<name>`` left by a test run that died (its pid no longer
    runs); returns those deleted. Only this helper's naming scheme is touched."""
    gone = []
    for ns in _listed():
        parts = ns.split("-")
        if (len(parts) == 3 and parts[0] == "pac" and parts[1].isdigit()
                and parts[2] in names and not Path(f"/proc/{parts[1]}").exists()):
            sh(IP, "netns", "del", ns, check=False)
            gone.append(ns)
    return gone


class Testbed:
    """Namespaces ``<prefix>-<host>`` joined by a bridge in ``<prefix>-br`` (module docstring).

    Parameters
    ----------
    hosts
        ``{name: IPv4 address}``; every address on one /24.
    prefix
        Namespace name prefix, unique per test run, e.g. ``pac-<pid>``.
    workdir
        Where the relay's control socket and logs go.
    """

    def __init__(self, hosts: Mapping[str, str], prefix: str, workdir: Path) -> None:
        if shutil.which("ip") is None or shutil.which("tc") is None:
            raise NetnsError("`ip`/`tc` not found: install the Debian package iproute2")
        self.prefix = prefix
        self.bridge_ns = f"{prefix}-br"
        self.hosts = {name: Host(name, addr, f"{prefix}-{name}", port=f"b-{name}")
                      for name, addr in hosts.items()}
        for h in self.hosts.values():
            if len(h.port) > 15:
                raise NetnsError(f"interface name {h.port!r} longer than 15 characters")
        self.workdir = workdir
        self.netem = netem_available()
        self.made: list[str] = []  # namespaces created, in order
        self.stale_removed: list[str] = []
        self._relays: dict[str, Relay] = {}
        self._qdiscs: set[tuple[str, str, str]] = set()  # (ns, dev, kind) in place

    # -- setup / teardown ---------------------------------------------------------------
    def __enter__(self) -> Testbed:
        try:
            self._create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        sh(IP, "netns", "del", ns, check=False)  # a leftover of a crashed run with this pid
        sh(IP, "netns", "add", ns)
        self.made.append(ns)
        sh(IP, "-n", ns, "link", "set", "lo", "up")

    def _create(self) -> None:
        self.stale_removed = remove_stale(["br", *self.hosts])
        br = self.bridge_ns
        self._add_ns(br)
        # STP off, no forwarding delay: a port forwards as soon as it is up
        sh(IP, "-n", br, "link", "add", BRIDGE, "type", "bridge", "stp_state", "0",
           "forward_delay", "0")
        sh(IP, "-n", br, "link", "set", BRIDGE, "up")
        for h in self.hosts.values():
            self._add_ns(h.ns)
            # made inside the bridge namespace, the peer moved straight into the host's:
            # no interface ever appears in the machine's own namespace
            sh(IP, "-n", br, "link", "add", h.port, "type", "veth", "peer", "name", h.dev,
               "netns", h.ns)
            sh(IP, "-n", br, "link", "set", h.port, "master", BRIDGE, "up")
            sh(IP, "-n", h.ns, "addr", "add", f"{h.address}/{PREFIX_LEN}", "dev", h.dev)
            sh(IP, "-n", h.ns, "link", "set", h.dev, "up")

    def close(self) -> None:
        """Stop the relays, delete every namespace made (their veths go with them). Raises
        :class:`NetnsError` if one is still listed afterwards."""
        for relay in list(self._relays.values()):
            relay.stop()
        self._relays.clear()
        for ns in reversed(self.made):
            sh(IP, "netns", "del", ns, check=False)
        listed = set(_listed())
        left = [ns for ns in self.made if ns in listed]
        self.made = left
        if left:
            raise NetnsError(f"namespaces left after delete: {left}")

    def namespaces(self) -> list[str]:
        """The namespaces of this testbed that ``ip netns list`` shows now."""
        listed = set(_listed())
        return [ns for ns in [self.bridge_ns, *(h.ns for h in self.hosts.values())]
                if ns in listed]

    def host(self, name: str) -> Host:
        return self.hosts[name]

    # -- faults -------------------------------------------------------------------------
    def _end(self, host: str, side: str) -> tuple[str, str]:
        h = self.hosts[host]
        if side == "host":
            return h.ns, h.dev
        if side == "bridge":
            return self.bridge_ns, h.port
        raise ValueError(f"side: expected 'host' or 'bridge', got {side!r}")

    def set_link(self, host: str, up: bool, side: str = "host") -> None:
        """``ip link set <dev> up|down`` on the host's end (``pac0``) or the bridge's end."""
        ns, dev = self._end(host, side)
        sh(IP, "-n", ns, "link", "set", dev, "up" if up else "down")

    def drop_all(self, host: str) -> str:
        """Drop every packet to and from ``host`` (link stays up): a qdisc on both ends.
        Returns the qdisc used (``netem loss 100%`` or ``pfifo limit 0``)."""
        spec = ["netem", "loss", "100%"] if self.netem else ["pfifo", "limit", "0"]
        for side in ("host", "bridge"):
            ns, dev = self._end(host, side)
            sh(TC, "-n", ns, "qdisc", "replace", "dev", dev, "root", *spec)
            self._qdiscs.add((ns, dev, spec[0]))
        return " ".join(spec)

    def clear_qdiscs(self, host: str) -> None:
        """Remove the root qdiscs :meth:`drop_all`/:meth:`impair` put on ``host``'s link."""
        for side in ("host", "bridge"):
            ns, dev = self._end(host, side)
            for key in [q for q in self._qdiscs if q[:2] == (ns, dev)]:
                sh(TC, "-n", ns, "qdisc", "del", "dev", dev, "root")
                self._qdiscs.discard(key)

    def impair(self, host: str, *, delay_ms: float = 0.0, loss_pct: float = 0.0) -> str:
        """Delay and/or random loss on what ``host`` sends (its egress), like ``tc qdisc
        replace dev pac0 root netem delay <D>ms loss <P>%`` inside the host's namespace.
        Returns a description of the mechanism used."""
        if self.netem:
            spec = ["netem"]
            if delay_ms:
                spec += ["delay", f"{delay_ms:g}ms"]
            if loss_pct:
                spec += ["loss", f"{loss_pct:g}%"]
            h = self.hosts[host]
            sh(TC, "-n", h.ns, "qdisc", "replace", "dev", h.dev, "root", *spec)
            self._qdiscs.add((h.ns, h.dev, "netem"))
            return "tc " + " ".join(spec) + f" on {host}'s {h.dev}"
        relay = self._relays.get(host)
        if relay is None:
            relay = self._relays[host] = Relay(self, self.hosts[host])
            relay.start()
        relay.configure(delay_s=delay_ms / 1000.0, loss=loss_pct / 100.0)
        return (f"userspace emulator (no sch_netem in this kernel): delay {delay_ms:g} ms, "
                f"loss {loss_pct:g}% on {host}'s egress")

    def clear_impairment(self, host: str) -> None:
        """Undo :meth:`impair` (the host's link is direct again)."""
        relay = self._relays.pop(host, None)
        if relay is not None:
            relay.stop()
        self.clear_qdiscs(host)


class Relay:
    """The userspace emulator in one host's path: ``b-<host>`` is taken off the bridge and
    the relay forwards frames between it and a new veth ``rb-<host>`` on the bridge."""

    def __init__(self, bed: Testbed, host: Host) -> None:
        self.bed, self.host = bed, host
        self.port_bridge = f"rb-{host.name}"  # on the bridge
        self.port_relay = f"ra-{host.name}"  # the relay's end of that pair
        self.control = bed.workdir / f"relay-{host.name}.sock"
        self.log = bed.workdir / f"relay-{host.name}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.attached = False

    def start(self) -> None:
        br, h = self.bed.bridge_ns, self.host
        sh(IP, "-n", br, "link", "add", self.port_relay, "type", "veth", "peer", "name",
           self.port_bridge)
        for dev in (self.port_relay, self.port_bridge, h.port):
            sh(IP, "-n", br, "link", "set", dev, "promisc", "on", "up")
        sh(IP, "-n", br, "link", "set", self.port_bridge, "master", BRIDGE)
        with contextlib.suppress(FileNotFoundError):
            self.control.unlink()
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                guarded(br, [sys.executable, str(HERE), "relay", "--host-port", h.port,
                             "--bridge-port", self.port_relay, "--control", str(self.control)]),
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        end = time.monotonic() + 10.0
        while True:  # bounded wait for the relay's control socket to answer
            try:
                self._send({"forward": False})
                break
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > end:
                    raise NetnsError(f"relay did not start: see {self.log}") from None
                threading.Event().wait(0.05)
        # swap: the host's port leaves the bridge, the relay's port is already on it
        sh(IP, "-n", br, "link", "set", h.port, "nomaster")
        self.attached = True

    def _send(self, msg: dict[str, Any]) -> None:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5.0)
            s.connect(str(self.control))
            s.sendall(json.dumps(msg).encode() + b"\n")
            reply = s.makefile("rb").readline()
        if reply.strip() != b"ok":
            raise NetnsError(f"relay refused {msg}: {reply!r}")

    def configure(self, *, delay_s: float, loss: float) -> None:
        self._send({"forward": True, "out": {"delay": delay_s, "loss": loss},
                    "in": {"delay": 0.0, "loss": 0.0}})

    def stop(self) -> None:
        br, h = self.bed.bridge_ns, self.host
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(OSError, NetnsError):
                self._send({"forward": False})
        if self.attached:
            sh(IP, "-n", br, "link", "set", self.port_bridge, "nomaster", check=False)
            sh(IP, "-n", br, "link", "set", h.port, "master", BRIDGE, check=False)
            self.attached = False
        if self.proc is not None:
            end_process(self.proc.pid, self.proc, timeout=5.0)
            self.proc = None
        sh(IP, "-n", br, "link", "del", self.port_relay, check=False)


# --------------------------------------------------------------------------- processes


def _start_time(pid: int) -> int | None:
    """Field 22 of /proc/<pid>/stat (start time in clock ticks), None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def children(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc/<pid>/task/*/children)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


def descendants(pid: int) -> dict[int, int | None]:
    """Every descendant of ``pid`` with its start time (to tell a reused pid apart)."""
    found: dict[int, int | None] = {}
    todo = children(pid)
    while todo:
        p = todo.pop()
        if p not in found:
            found[p] = _start_time(p)
            todo += children(p)
    return found


def still_running(pids: Mapping[int, int | None]) -> list[int]:
    """The pids of ``pids`` that still run (same start time; zombies count as ended)."""
    left = []
    for pid, started in pids.items():
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and _start_time(pid) == started:
            left.append(pid)
    return left


def end_process(pid: int, popen: subprocess.Popen[Any] | None = None, *,
                sig: int = signal.SIGTERM, timeout: float = 15.0) -> int | None:
    """Send ``sig`` to ``pid``, wait up to ``timeout`` s, then SIGKILL. Returns the exit status
    (None if not our child)."""
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, sig)
    if popen is None:
        return None
    try:
        return popen.wait(timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        popen.wait(10.0)
        return popen.returncode


# --------------------------------------------------------------------------- live events


@dataclass
class Events:
    """The observer's JSON-lines stream, read incrementally (:meth:`poll`).

    ``m[k]`` receive time (monotonic, system-wide) of measurement k and its ``u_applied``;
    ``controls`` every control ``(t, k, fid, u, alive, missing, fallback)``; ``reports``
    ``{wid: [(t, k)]}``; ``tokens`` liveliness ``(t, key, up)``.
    """

    path: Path
    m: dict[int, tuple[float, float]] = field(default_factory=dict)
    controls: list[dict[str, Any]] = field(default_factory=list)
    reports: dict[str, list[tuple[float, int]]] = field(default_factory=dict)
    tokens: list[tuple[float, str, bool]] = field(default_factory=list)
    started: float | None = None
    _offset: int = 0
    _partial: bytes = b""

    def poll(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()
        for line in lines:
            if line:
                self._add(json.loads(line))

    def _add(self, ev: dict[str, Any]) -> None:
        e, t = ev["e"], ev["t"]
        if e == "m":
            self.m.setdefault(ev["k"], (t, ev["u_applied"]))
        elif e == "c":
            self.controls.append(ev)
        elif e == "r":
            self.reports.setdefault(ev["wid"], []).append((t, ev["k"]))
        elif e == "l":
            self.tokens.append((t, ev["key"], ev["up"]))
        elif e == "start":
            self.started = t

    def wait(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        """Poll until ``cond()`` is truthy (returning it); AssertionError naming ``what``
        after ``timeout`` seconds."""
        end = time.monotonic() + timeout
        pause = threading.Event()  # never set: a bounded poll interval
        while True:
            self.poll()
            got = cond()
            if got:
                return got
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            pause.wait(0.05)

    @property
    def last_tick(self) -> int | None:
        return max(self.m) if self.m else None

    def tick_at(self, t: float) -> int | None:
        """The tick in flight at monotonic time ``t``: the last measurement seen before it."""
        ks = [k for k, (tk, _) in self.m.items() if tk <= t]
        return max(ks) if ks else None

    def alive_tokens(self, role: str) -> set[str]:
        """Ids of role's tokens present now (as the observer sees them)."""
        up: set[str] = set()
        for _, key, alive in self.tokens:
            parts = key.split("/")
            if len(parts) >= 5 and parts[-3] == "alive" and parts[-2] == role:
                (up.add if alive else up.discard)(parts[-1])
        return up

    def token_event(self, wid: str, up: bool, after: float) -> float | None:
        """Time of the first worker-``wid`` token event ``up`` after ``after``."""
        for t, key, alive in self.tokens:
            if t > after and alive == up and key.endswith(f"/alive/worker/{wid}"):
                return t
        return None

    def first_control(self, pred: Callable[[dict[str, Any]], bool], after: float
                      ) -> dict[str, Any] | None:
        for c in self.controls:
            if c["t"] > after and pred(c):
                return c
        return None

    def applied(self) -> dict[int, dict[str, Any]]:
        """Per tick, the control the plant applied: the first one for k whose u equals
        ``u_applied`` of measurement k+1 (the rule of pac.observe.recording.recording_to_arrays)."""
        out: dict[int, dict[str, Any]] = {}
        for c in self.controls:
            nxt = self.m.get(c["k"] + 1)
            if c["k"] not in out and nxt is not None and c["u"] == nxt[1]:
                out[c["k"]] = c
        return out


# --------------------------------------------------------------------------- observer


def observe_main(args: argparse.Namespace) -> int:
    """A passive observer, a zenoh client of the hub: every sample and token event of
    ``pac/<vehicle>/**`` to an MCAP file (pac.observe.recording's format) and a JSON-lines
    summary, until SIGTERM/SIGINT."""
    from pac import wire
    from pac.bus import EventQueue, client_config, open_when_answered
    from pac.observe.recording import RecordingWriter

    stop = _stop_on_signals()
    queue: EventQueue[tuple[float, int, str, bytes | bool]] = EventQueue(maxsize=1 << 20)
    writer = RecordingWriter(args.mcap, vehicle=args.vehicle)
    cfg = client_config(args.connect)  # of the hub: it routes every key to its clients
    clock, wall = time.monotonic, time.time_ns
    try:
        bus = open_when_answered(cfg, stop)
        if bus is None:
            return 0
        with bus, open(args.jsonl, "w") as out:
            bus.subscribe(wire.vehicle_expr(args.vehicle),
                          lambda k, p: queue.put((clock(), wall(), k, p)))
            bus.watch_liveliness(wire.alive_expr(args.vehicle),
                                 lambda k, a: queue.put((clock(), wall(), k, a)), history=True)
            out.write(json.dumps({"e": "start", "t": clock()}) + "\n")
            out.flush()
            while not stop.is_set():
                first = queue.get(timeout=0.1)
                if first is None:
                    continue
                for t, ns, key, data in [first, *queue.drain()]:
                    if isinstance(data, bool):
                        writer.add_liveliness(ns, key, data)
                        line: dict[str, Any] | None = {"e": "l", "t": t, "key": key,
                                                       "up": data}
                    else:
                        writer.add_sample(ns, key, data)
                        line = _summarize(wire, key, data, t)
                    if line is not None:
                        out.write(json.dumps(line) + "\n")
                out.flush()
    finally:
        writer.close()
    return 0


def _summarize(wire: Any, key: str, payload: bytes, t: float) -> dict[str, Any] | None:
    try:
        msg = wire.decode_any(key, payload)
    except wire.WireError:
        return None
    if isinstance(msg, wire.Measurement):
        return {"e": "m", "t": t, "k": msg.k, "u_applied": msg.u_applied}
    if isinstance(msg, wire.FusionControl):
        return {"e": "c", "t": t, "k": msg.k, "fid": msg.fid, "u": msg.u,
                "alive": list(msg.alive), "missing": list(msg.missing),
                "fallback": msg.fallback}
    if isinstance(msg, wire.WorkerReport):
        return {"e": "r", "t": t, "k": msg.k, "wid": msg.wid}
    return None


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


# --------------------------------------------------------------------------- relay

ETH_P_ALL: Final = 0x0003
SOL_PACKET: Final = 263
PACKET_VNET_HDR: Final = 15  # frames carry a virtio_net_hdr: offloads (checksum, GSO) kept
PACKET_IGNORE_OUTGOING: Final = 23
PACKET_OUTGOING: Final = 4
VNET_HDR_LEN: Final = 10
MAX_FRAME: Final = VNET_HDR_LEN + 65536 + 64


@dataclass
class _Direction:
    delay: float = 0.0
    loss: float = 0.0
    sent: int = 0
    dropped: int = 0


def relay_main(args: argparse.Namespace) -> int:
    """Forward every frame between two interfaces of one namespace, delaying and dropping
    frames per direction (``out``: from ``--host-port``, i.e. the host's egress; ``in``: to
    it). A userspace stand-in for ``tc netem`` on kernels without sch_netem.

    Packet sockets with ``PACKET_VNET_HDR`` read each frame with its offload state (checksum
    still to compute, GSO segment size) and hand it on as it was, so the kernel finishes the
    checksums and segmentation as it would on a bridge. Control: a UNIX socket taking one
    JSON line per connection, ``{"forward": bool, "out": {"delay": s, "loss": p}, "in": {...}}``,
    answered ``ok``. Starts not forwarding (every frame dropped)."""
    stop = _stop_on_signals()
    rng = random.Random(args.seed)

    def open_port(ifname: str) -> socket.socket:
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.setsockopt(SOL_PACKET, PACKET_VNET_HDR, 1)
        with contextlib.suppress(OSError):
            s.setsockopt(SOL_PACKET, PACKET_IGNORE_OUTGOING, 1)
        s.bind((ifname, 0))
        s.setblocking(False)
        return s

    host, bridge = open_port(args.host_port), open_port(args.bridge_port)
    ctl = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(args.control)
    ctl.bind(args.control)
    ctl.listen(4)
    ctl.setblocking(False)
    dirs = {"out": _Direction(), "in": _Direction()}
    route = {host.fileno(): (bridge, dirs["out"]), bridge.fileno(): (host, dirs["in"])}
    forward = False
    pending: list[tuple[float, int, socket.socket, bytes]] = []  # (due, seq, to, frame)
    seq = 0
    while not stop.is_set():
        now = time.monotonic()
        while pending and pending[0][0] <= now:
            _, _, to, frame = heapq.heappop(pending)
            with contextlib.suppress(OSError):  # e.g. the far end is down: a lost frame
                to.send(frame)
        timeout = 0.1 if not pending else max(0.0, min(0.1, pending[0][0] - now))
        try:
            ready, _, _ = select.select([host, bridge, ctl], [], [], timeout)
        except InterruptedError:
            continue
        for s in ready:
            if s is ctl:
                forward = _relay_control(ctl, dirs, forward)
                continue
            while True:
                try:
                    frame, addr = s.recvfrom(MAX_FRAME)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if addr[2] == PACKET_OUTGOING:
                    continue
                to, d = route[s.fileno()]
                if not forward or (d.loss and rng.random() < d.loss):
                    d.dropped += 1
                    continue
                d.sent += 1
                if d.delay > 0:
                    seq += 1
                    heapq.heappush(pending, (time.monotonic() + d.delay, seq, to, frame))
                else:
                    with contextlib.suppress(OSError):
                        to.send(frame)
    print(json.dumps({k: vars(v) for k, v in dirs.items()}), flush=True)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(args.control)
    return 0


def _relay_control(ctl: socket.socket, dirs: dict[str, _Direction], forward: bool) -> bool:
    try:
        conn, _ = ctl.accept()
    except BlockingIOError:
        return forward
    with conn:
        conn.settimeout(2.0)
        try:
            msg = json.loads(conn.makefile("rb").readline())
            forward = bool(msg.get("forward", forward))
            for name in ("out", "in"):
                spec = msg.get(name, {})
                d = dirs[name]
                d.delay = float(spec.get("delay", d.delay))
                d.loss = float(spec.get("loss", d.loss))
            conn.sendall(b"ok\n")
        except (OSError, ValueError, AttributeError) as exc:
            with contextlib.suppress(OSError):
                conn.sendall(f"error {exc}\n".encode())
    return forward


# --------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/netns.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("observe", help="record the loop (MCAP + JSON lines)")
    o.add_argument("--connect", required=True, help="the hub's endpoint")
    o.add_argument("--vehicle", default="auv0")
    o.add_argument("--mcap", type=Path, required=True)
    o.add_argument("--jsonl", type=Path, required=True)
    r = sub.add_parser("relay", help="forward frames between two interfaces, impaired")
    r.add_argument("--host-port", required=True)
    r.add_argument("--bridge-port", required=True)
    r.add_argument("--control", required=True)
    r.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    return observe_main(args) if args.cmd == "observe" else relay_main(args)


if __name__ == "__main__":
    sys.exit(main())
