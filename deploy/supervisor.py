"""Supervise a host's pac processes: start them, restart the ones that die (exponential back-off),
stop them all cleanly — and never leave one behind.

The contract (docs/architecture.md §7: "restart on death with back-off, clean stop on
SIGINT/SIGTERM"):

* A child that ends by a signal or a non-zero exit is restarted after ``backoff_initial``,
  doubling at each consecutive failure up to ``backoff_max``. A child that stays up
  ``stable_after`` seconds has its back-off and its failure count reset. After ``max_restarts``
  *consecutive* failures (none of them stable) the supervisor gives up on it; ``None`` never
  gives up. Counting consecutive failures rather than a lifetime total keeps a deployment that
  is faulted now and then (a worker killed every few minutes) supervised forever, while a child
  that cannot start at all is abandoned after a bounded number of tries.
* A child that exits 0 has finished and is not restarted; nor is a child whose spec says
  ``restart=False``.
* Children are started through :mod:`pac.deploy.orphan_guard` (``PR_SET_PDEATHSIG = SIGKILL``):
  if the supervisor dies, even by SIGKILL, its children die too. The kernel sends that signal
  when the *thread* that forked the child ends, so every child is forked by the supervisor's
  monitor thread, which lives until every child has been reaped.
* Each child runs in its own session (``start_new_session=True``): a Ctrl-C in the terminal
  signals the supervisor's foreground process group only; the supervisor then stops its
  children itself, in order (SIGTERM by pid, SIGKILL by pid after ``timeout``), and reaps them.
* Processes are only ever signalled by pid, and a pid is only signalled while the supervisor
  holds the lock under which children are reaped, so it cannot have been reused.

Events (started, exited with code or signal, restarted, gave up) go to ``on_event`` (called on
the monitor thread; keep it short) and to the ``pac.deploy.supervisor`` logger. A child's stdout and
stderr go to ``<log_dir>/<name>.log`` (appended, one header line per start) when ``log_dir`` is
given, else they are inherited.

Example::

    specs = [ProcessSpec("worker-j1", ("pac", "worker", "--id", "j1", "sim2", "--run", "r1"))]
    with Supervisor(specs, log_dir=Path("logs")) as sup:
        sup.signal("worker-j1", signal.SIGKILL)   # fault injection: it comes back
"""

from __future__ import annotations

import logging
import os
import re
import signal as _signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Final

log = logging.getLogger("pac.deploy.supervisor")

#: The exec wrapper every child is started through.
ORPHAN_GUARD: Final = Path(__file__).with_name("orphan_guard.py")

_NAME_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.@+-]*")
_IDENT_RE: Final = re.compile(r"[!-~]+( [!-~]+)*")  # a spare's stdin line

#: States a child can be in; the last three are final.
NEW, RUNNING, BACKOFF, FINISHED, GAVE_UP, STOPPED = (
    "new", "running", "backoff", "finished", "gave_up", "stopped")
_FINAL: Final = frozenset({FINISHED, GAVE_UP, STOPPED})
#: How long a stop waits after SIGTERM before it sends SIGKILL [s] (``pac launch
#: --stop-timeout``, ``pac run``'s stop).
STOP_TIMEOUT_S: Final = 5.0


@dataclass(frozen=True)
class ProcessSpec:
    """One supervised process.

    Attributes
    ----------
    name : unique within a supervisor; names the log file (``[A-Za-z0-9_.@+-]``).
    argv : the program and its arguments (``argv[0]`` is looked up on PATH).
    restart : restart it when it dies (a signal or a non-zero exit); exit 0 is never restarted.
    env : extra environment variables, added to the supervisor's own environment.
    group, ident : when this process dies, a running spare of ``group`` takes its place at
        once, told ``ident`` on its stdin, instead of a fresh start after the back-off.
    spare : this process is ``group``'s spare: started with a pipe on stdin, it waits (imports
        done, session open) for the ``ident`` of the process it is to become. A new spare is
        started as soon as one takes over.
    """

    name: str
    argv: tuple[str, ...]
    restart: bool = True
    env: Mapping[str, str] | None = field(default=None, hash=False)
    group: str | None = None
    ident: str | None = None
    spare: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.fullmatch(self.name):
            raise ValueError(f"ProcessSpec.name: expected [A-Za-z0-9_.@+-]+, got {self.name!r}")
        if isinstance(self.argv, str):
            raise ValueError(f"ProcessSpec.argv of {self.name!r}: expected a sequence of "
                             f"strings, got the string {self.argv!r}")
        argv = tuple(self.argv)
        if not argv or not all(isinstance(a, str) for a in argv):
            raise ValueError(f"ProcessSpec.argv of {self.name!r}: expected a non-empty "
                             f"sequence of strings, got {self.argv!r}")
        object.__setattr__(self, "argv", argv)
        if self.env is not None:
            env = dict(self.env)
            if not all(isinstance(k, str) and isinstance(v, str) for k, v in env.items()):
                raise ValueError(f"ProcessSpec.env of {self.name!r}: expected str -> str, "
                                 f"got {self.env!r}")
            object.__setattr__(self, "env", env)
        if self.spare and self.group is None:
            raise ValueError(f"ProcessSpec of {self.name!r}: a spare needs a group")
        if self.group is not None and not self.spare and not (
                isinstance(self.ident, str) and _IDENT_RE.fullmatch(self.ident)):
            raise ValueError(f"ProcessSpec.ident of {self.name!r}: a member of group "
                             f"{self.group!r} needs an ident ([!-~]+, words separated by "
                             f"single spaces), got {self.ident!r}")


@dataclass(frozen=True)
class SupervisorEvent:
    """Something that happened to a supervised process.

    kind : ``"started"`` (first start), ``"exited"``, ``"restarted"`` (started again after a
        failure, ``pid`` is the new one) or ``"gave_up"``.
    returncode : for ``"exited"``: the exit status, negative for a signal (as ``Popen``).
    signal : for ``"exited"`` by a signal: its number.
    restarts : how many times the process had been restarted when this happened.
    delay : for ``"exited"`` when a restart follows: seconds until it.
    by_stop : for ``"exited"``: it ended because :meth:`Supervisor.stop` stopped it.
    by_spare : for ``"exited"``: a ready spare takes its place at once (no restart delay).
    """

    kind: str
    name: str
    pid: int | None
    returncode: int | None = None
    signal: int | None = None
    restarts: int = 0
    delay: float | None = None
    by_stop: bool = False
    by_spare: bool = False

    def describe(self) -> str:
        who = f"{self.name} (pid {self.pid})" if self.pid is not None else self.name
        if self.kind == "exited":
            if self.signal is not None:
                how = f"killed by {_signal_name(self.signal)}"
            else:
                how = f"exited with code {self.returncode}"
            then = ("; a ready spare takes its place" if self.by_spare
                    else f"; restarting in {self.delay:.2f} s" if self.delay is not None else "")
            return f"{who} {how}{then}"
        if self.kind == "restarted":
            return f"{who} restarted (restart {self.restarts})"
        if self.kind == "gave_up":
            return f"{self.name}: gave up after {self.restarts} restarts"
        return f"{who} {self.kind}"


EventCallback = Callable[[SupervisorEvent], None]


#: The environment variable that tells a spare which descriptor to write one byte to when it
#: is ready to take over (imports done, session open).
READY_FD_ENV: Final = "PAC_SPARE_READY_FD"


def _close_pipes(c: _Child) -> None:
    """Close a spare's pipes once it has exited or taken over (no descriptor left behind)."""
    if c.popen is not None and c.popen.stdin is not None and not c.popen.stdin.closed:
        c.popen.stdin.close()
    if c.ready_fd is not None:
        os.close(c.ready_fd)
        c.ready_fd, c.ready = None, False


def _is_ready(c: _Child) -> bool:
    """Whether a spare has written to its readiness pipe (checked without blocking)."""
    if not c.ready and c.ready_fd is not None:
        try:
            c.ready = bool(os.read(c.ready_fd, 64))
        except BlockingIOError:
            pass
    return c.ready


def _signal_name(sig: int) -> str:
    try:
        return _signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


class _Child:
    """Mutable bookkeeping of one process; only touched under the supervisor's lock."""

    def __init__(self, spec: ProcessSpec) -> None:
        self.spec = spec
        self.state = NEW
        self.popen: subprocess.Popen[bytes] | None = None
        self.started_at = 0.0
        self.restarts = 0
        self.failures = 0        # consecutive failures, reset once stable
        self.due = 0.0           # monotonic time of the pending restart (BACKOFF)
        self.returncode: int | None = None
        self.restart = spec.restart  # may be changed by Supervisor.set_restart
        self.ready_fd: int | None = None  # a spare's readiness pipe (read end, non-blocking)
        self.ready = False  # a spare has said it is ready on that pipe
        self.kill_at: float | None = None  # retired: SIGKILL by pid if still up then

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None


class Supervisor:
    """Start, watch, restart and stop a set of processes (see the module docstring).

    Parameters
    ----------
    specs : the processes, started in this order by :meth:`start`.
    backoff_initial, backoff_max : first and largest delay (s) before a restart.
    max_restarts : consecutive failures tolerated before giving up; ``None``: no limit.
    stable_after : seconds up after which a child's back-off and failure count reset.
    log_dir : where ``<name>.log`` files go (created); ``None``: children inherit stdout/stderr.
    on_event : called with each :class:`SupervisorEvent`, on the monitor thread.
    poll_interval : how often (s) the monitor thread checks its children.
    """

    def __init__(self, specs: Iterable[ProcessSpec], *, backoff_initial: float = 0.2,
                 backoff_max: float = 5.0, max_restarts: int | None = 20,
                 stable_after: float = 10.0, log_dir: Path | str | None = None,
                 on_event: EventCallback | None = None, poll_interval: float = 0.05) -> None:
        specs = list(specs)
        names = [s.name for s in specs]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"Supervisor: duplicate process names {dupes}")
        if not backoff_initial > 0 or not backoff_max >= backoff_initial:
            raise ValueError(f"Supervisor: need 0 < backoff_initial <= backoff_max, got "
                             f"{backoff_initial!r}, {backoff_max!r}")
        if max_restarts is not None and max_restarts < 0:
            raise ValueError(f"Supervisor.max_restarts: expected >= 0 or None, "
                             f"got {max_restarts!r}")
        if not poll_interval > 0 or not stable_after >= 0:
            raise ValueError("Supervisor: poll_interval must be > 0 and stable_after >= 0")
        self._children = {s.name: _Child(s) for s in specs}
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self.max_restarts = max_restarts
        self.stable_after = float(stable_after)
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self._on_event = on_event
        self._poll = float(poll_interval)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._stop_requested = threading.Event()
        self._spawned = threading.Event()
        self._stop_timeout = STOP_TIMEOUT_S
        self._thread: threading.Thread | None = None
        self._stopped = False
        self._added: list[ProcessSpec] = []  # started by the monitor thread at its next poll

    # ------------------------------------------------------------------ public API

    def add(self, spec: ProcessSpec, timeout: float = 5.0) -> int | None:
        """Start one more process while running (a moving bank's newcomer): a ready spare of
        its group takes it on at once, told ``spec.ident``, and a new spare is started; else
        a fresh process. Forked by the monitor thread like every child. Returns its pid once
        started (None if not within ``timeout``)."""
        with self._changed:
            if spec.name in self._children:
                raise ValueError(f"Supervisor: a process named {spec.name!r} exists")
            if self._stopped or self._thread is None:
                raise RuntimeError("Supervisor: add() needs a running supervisor")
            self._added.append(spec)
            self._changed.wait_for(lambda: spec.name in self._children
                                   and self._children[spec.name].state != NEW, timeout)
            c = self._children.get(spec.name)
            return c.pid if c is not None and self._alive(c) else None

    def retire(self, name: str, timeout: float = STOP_TIMEOUT_S) -> int | None:
        """Stop ``name`` for good (a moving bank's retired hypothesis): never restarted,
        SIGTERM by its pid now and SIGKILL by its pid if it is still up after ``timeout``
        seconds. Returns the pid signalled (None: it was not running)."""
        with self._changed:
            c = self._child(name)
            c.restart = False
            if c.state == BACKOFF:
                c.state = FINISHED
            pid = c.pid if self._alive(c) else None
            if pid is not None:
                os.kill(pid, _signal.SIGTERM)
                os.kill(pid, _signal.SIGCONT)  # a stopped one too
                c.kill_at = time.monotonic() + max(0.0, timeout)
            self._changed.notify_all()
            return pid

    def names(self) -> list[str]:
        """The processes' names, in start order."""
        return list(self._children)

    def start(self) -> None:
        """Start every process (from the monitor thread) and return once all are spawned.
        Calling it again is a no-op; after :meth:`stop` it raises RuntimeError."""
        if self._stopped:
            raise RuntimeError("Supervisor: cannot start after stop()")
        if self._thread is not None:
            return
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._monitor, name="supervisor-monitor",
                                        daemon=True)
        self._thread.start()
        self._spawned.wait()

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM every child by pid, SIGKILL the ones still up after ``timeout`` seconds,
        reap them all; pending restarts are cancelled. Idempotent."""
        self._stopped = True
        thread = self._thread
        if thread is None:
            with self._changed:
                for c in self._children.values():
                    c.state = STOPPED
                self._changed.notify_all()
            return
        if not self._stop_requested.is_set():
            self._stop_timeout = max(0.0, float(timeout))
            self._stop_requested.set()
        if threading.current_thread() is not thread:
            thread.join()

    def pid(self, name: str) -> int | None:
        """The pid of the running process ``name``, else None."""
        with self._lock:
            c = self._child(name)
            return c.pid if self._alive(c) else None

    def alive(self, name: str) -> bool:
        """Whether ``name`` is running now (checked, not cached)."""
        with self._lock:
            return self._alive(self._child(name))

    def restarts(self, name: str) -> int:
        """How many times ``name`` has been restarted."""
        with self._lock:
            return self._child(name).restarts

    def state(self, name: str) -> str:
        """``new``, ``running``, ``backoff`` (restart pending), or final: ``finished`` (exit 0
        or restart=False), ``gave_up`` or ``stopped``."""
        with self._lock:
            return self._child(name).state

    def returncode(self, name: str) -> int | None:
        """The last exit status of ``name`` (negative: killed by that signal), None if it has
        not exited yet."""
        with self._lock:
            return self._child(name).returncode

    def set_restart(self, name: str, restart: bool) -> None:
        """Change whether ``name`` is restarted when it dies (e.g. ``False`` before killing
        it for good). Turning it off while a restart is pending cancels the restart."""
        with self._changed:
            c = self._child(name)
            c.restart = bool(restart)
            if not c.restart and c.state == BACKOFF:
                c.state = FINISHED
                self._changed.notify_all()

    def signal(self, name: str, sig: int) -> int:
        """Send ``sig`` to the running process ``name`` by pid (fault injection); returns the
        pid. ProcessLookupError if it is not running."""
        with self._lock:
            c = self._child(name)
            if not self._alive(c) or c.popen is None:
                raise ProcessLookupError(f"{name} is not running (state {c.state})")
            os.kill(c.popen.pid, sig)
            return c.popen.pid

    def wait_for(self, name: str, timeout: float | None = None) -> int | None:
        """Wait until ``name`` is done for good (finished, gave up or stopped) and return its
        last exit status; None if ``timeout`` seconds pass first."""
        with self._changed:
            c = self._child(name)
            if self._changed.wait_for(lambda: c.state in _FINAL, timeout):
                return c.returncode
            return None

    def finished(self) -> bool:
        """True when no process is running or waiting to be restarted."""
        with self._lock:
            return all(c.state in _FINAL for c in self._children.values() if not c.spec.spare)

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # ------------------------------------------------------------------ monitor thread

    def _child(self, name: str) -> _Child:
        try:
            return self._children[name]
        except KeyError:
            raise KeyError(f"no process named {name!r}; have {list(self._children)}") from None

    @staticmethod
    def _alive(c: _Child) -> bool:
        # poll() reaps; it is only called under the lock, so the monitor sees the same result
        return c.state == RUNNING and c.popen is not None and c.popen.poll() is None

    def _monitor(self) -> None:
        events: list[SupervisorEvent] = []
        try:
            with self._changed:
                for c in self._children.values():
                    events += self._spawn(c, restart=False)
                self._changed.notify_all()
            self._spawned.set()
            self._dispatch(events)
            while not self._stop_requested.wait(self._poll):
                with self._changed:
                    events = self._check(time.monotonic())
                    if events:
                        self._changed.notify_all()
                self._dispatch(events)
        except BaseException:
            log.exception("supervisor monitor failed; stopping every child")
            raise
        finally:
            self._spawned.set()
            self._terminate_all()

    def _check(self, now: float) -> list[SupervisorEvent]:
        events: list[SupervisorEvent] = []
        while self._added:
            events += self._start_added(self._added.pop(0), now)
        for c in list(self._children.values()):
            if c.state == RUNNING and c.popen is not None:
                rc = c.popen.poll()
                if rc is None:
                    if c.kill_at is not None and now >= c.kill_at:
                        log.warning("%s (pid %d) retired but still up; sending SIGKILL",
                                    c.spec.name, c.popen.pid)
                        os.kill(c.popen.pid, _signal.SIGKILL)
                        c.kill_at = None
                    if c.failures and now - c.started_at >= self.stable_after:
                        c.failures = 0
                else:
                    events += self._exited(c, rc, now)
            elif c.state == BACKOFF and now >= c.due:
                events += self._spawn(c, restart=True)
        return events

    def _exited(self, c: _Child, rc: int, now: float) -> list[SupervisorEvent]:
        _close_pipes(c)
        c.returncode = rc
        pid = c.pid
        sig = -rc if rc < 0 else None
        if now - c.started_at >= self.stable_after:
            c.failures = 0
        if rc == 0 or not c.restart:
            c.state = FINISHED
            return [SupervisorEvent("exited", c.spec.name, pid, rc, sig, c.restarts)]
        if self.max_restarts is not None and c.failures >= self.max_restarts:
            c.state = GAVE_UP
            return [SupervisorEvent("exited", c.spec.name, pid, rc, sig, c.restarts),
                    SupervisorEvent("gave_up", c.spec.name, None, rc, sig, c.restarts)]
        spare = self._spare_for(c)
        if spare is not None:
            exited = SupervisorEvent("exited", c.spec.name, pid, rc, sig, c.restarts, 0.0,
                                     by_spare=True)
            taken = self._take_over(c, spare, now)
            if taken:
                return [exited, *taken]
        delay = min(self.backoff_initial * 2.0 ** c.failures, self.backoff_max)
        c.failures += 1
        c.due = now + delay
        c.state = BACKOFF
        return [SupervisorEvent("exited", c.spec.name, pid, rc, sig, c.restarts, delay)]

    def _start_added(self, spec: ProcessSpec, now: float) -> list[SupervisorEvent]:
        c = self._children[spec.name] = _Child(spec)
        spare = self._spare_for(c)
        if spare is not None:
            taken = self._take_over(c, spare, now)
            if taken:
                c.restarts = c.failures = 0  # a first start, by a spare
                return [SupervisorEvent("started", spec.name, c.pid), *taken[1:]]
        return self._spawn(c, restart=False)

    def _spare_for(self, c: _Child) -> _Child | None:
        if c.spec.group is None or c.spec.spare:
            return None
        for s in self._children.values():
            if s.spec.spare and s.spec.group == c.spec.group and self._alive(s) and _is_ready(s):
                return s
        return None  # none, or still starting: a plain restart

    def _take_over(self, c: _Child, spare: _Child, now: float) -> list[SupervisorEvent]:
        """The spare becomes ``c`` (told its ident); a new spare is started."""
        assert spare.popen is not None and spare.popen.stdin is not None
        try:
            spare.popen.stdin.write(f"{c.spec.ident}\n".encode())
            spare.popen.stdin.close()
        except OSError as exc:  # it died just now: a plain restart instead
            log.warning("%s: spare %s (pid %d) unusable: %s", c.spec.name, spare.spec.name,
                        spare.popen.pid, exc)
            return []
        _close_pipes(spare)
        c.popen, spare.popen = spare.popen, None
        c.restarts += 1
        c.failures += 1
        c.started_at = now
        c.state = RUNNING
        if self.log_dir is not None:
            with open(self.log_dir / f"{c.spec.name}.log", "ab") as out:
                out.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} restart {c.restarts}: "
                          f"spare pid {c.pid} took over (its output: "
                          f"{spare.spec.name}.log)\n".encode())
        taken = SupervisorEvent("restarted", c.spec.name, c.pid, restarts=c.restarts)
        return [taken, *self._spawn(spare, restart=False)]

    def _spawn(self, c: _Child, *, restart: bool) -> list[SupervisorEvent]:
        spec = c.spec
        argv = [sys.executable, "-S", str(ORPHAN_GUARD), "--ppid", str(os.getpid()), "--",
                *spec.argv]
        env = None if spec.env is None else {**os.environ, **spec.env}
        stdin = subprocess.PIPE if spec.spare else subprocess.DEVNULL  # a spare's ident
        pass_fds: tuple[int, ...] = ()
        if spec.spare:
            c.ready_fd, ready_w = os.pipe()
            os.set_blocking(c.ready_fd, False)
            pass_fds = (ready_w,)
            env = {**(env if env is not None else os.environ), READY_FD_ENV: str(ready_w)}
        if restart:
            c.restarts += 1
        c.started_at = time.monotonic()
        try:
            if self.log_dir is None:
                c.popen = subprocess.Popen(argv, stdin=stdin, env=env, pass_fds=pass_fds,
                                           start_new_session=True)
            else:
                with open(self.log_dir / f"{spec.name}.log", "ab") as out:
                    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
                    what = f"restart {c.restarts}" if restart else "start"
                    out.write(f"--- {stamp} {what}: {' '.join(spec.argv)}\n".encode())
                    out.flush()
                    c.popen = subprocess.Popen(argv, stdin=stdin, stdout=out,
                                               stderr=subprocess.STDOUT, env=env,
                                               pass_fds=pass_fds, start_new_session=True)
        except OSError as exc:
            log.error("%s: cannot start %s: %s", spec.name, spec.argv[0], exc)
            c.popen = None
            for fd in pass_fds:
                os.close(fd)
            c.state = RUNNING  # so that _exited's bookkeeping applies
            return self._exited(c, 127, c.started_at)
        for fd in pass_fds:
            os.close(fd)  # the spare's end
        c.state = RUNNING
        kind = "restarted" if restart else "started"
        return [SupervisorEvent(kind, spec.name, c.popen.pid, restarts=c.restarts)]

    def _terminate_all(self) -> None:
        events: list[SupervisorEvent] = []
        with self._changed:
            running = []
            for c in self._children.values():
                if c.state == RUNNING and c.popen is not None:
                    if c.popen.poll() is None:
                        os.kill(c.popen.pid, _signal.SIGTERM)
                        os.kill(c.popen.pid, _signal.SIGCONT)  # a SIGSTOPped child too
                        running.append(c)
                    else:  # died on its own just before the stop
                        events += self._final_exit(c, by_stop=False)
                elif c.state not in _FINAL:
                    c.state = STOPPED
            self._changed.notify_all()
        deadline = time.monotonic() + self._stop_timeout
        idle = threading.Event()  # never set: a bounded, interruptible pause
        while running and time.monotonic() < deadline:
            with self._changed:
                still = [c for c in running if c.popen is not None and c.popen.poll() is None]
                for c in running:
                    if c not in still:
                        events += self._final_exit(c)
                running = still
                self._changed.notify_all()
            if running:
                idle.wait(min(self._poll, max(0.0, deadline - time.monotonic())))
        with self._changed:
            for c in running:
                assert c.popen is not None
                if c.popen.poll() is None:
                    log.warning("%s (pid %d) ignored SIGTERM for %.1f s; sending SIGKILL",
                                c.spec.name, c.popen.pid, self._stop_timeout)
                    os.kill(c.popen.pid, _signal.SIGKILL)
            for c in running:
                assert c.popen is not None
                try:
                    c.popen.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    log.error("%s (pid %d) survived SIGKILL for 10 s (uninterruptible?)",
                              c.spec.name, c.popen.pid)
                    continue
                events += self._final_exit(c)
            self._changed.notify_all()
        self._dispatch(events)

    @staticmethod
    def _final_exit(c: _Child, by_stop: bool = True) -> list[SupervisorEvent]:
        assert c.popen is not None
        _close_pipes(c)
        rc = c.popen.returncode
        c.returncode = rc
        c.state = STOPPED
        sig = -rc if rc is not None and rc < 0 else None
        return [SupervisorEvent("exited", c.spec.name, c.popen.pid, rc, sig, c.restarts,
                                by_stop=by_stop)]

    def _dispatch(self, events: list[SupervisorEvent]) -> None:
        for ev in events:
            level = logging.INFO
            if ev.kind == "gave_up":
                level = logging.ERROR
            elif ev.kind == "exited" and ev.returncode != 0 and not ev.by_stop:
                level = logging.WARNING
            log.log(level, "%s", ev.describe())
            if self._on_event is not None:
                try:
                    self._on_event(ev)
                except Exception:
                    log.exception("supervisor on_event callback failed for %s", ev)


# ---------------------------------------------------------------------------------------------


def run_supervised(specs: Iterable[ProcessSpec], stop_event: threading.Event | None = None, *,
                   stop_timeout: float = STOP_TIMEOUT_S, on_event: EventCallback | None = None,
                   on_poll: Callable[[Supervisor], None] | None = None,
                   **supervisor_options: Any) -> int:
    """Supervise ``specs`` until ``stop_event`` is set (SIGINT, SIGTERM and SIGHUP set it when
    called from the main thread) or every process is done; then stop them all. ``on_poll``,
    if given, is called with the running supervisor every 0.1 s from the calling thread (a
    moving bank's :class:`pac.deploy.bank.BankFollower` acts there).

    Returns 0 after a clean stop, 1 if a process was given up on or a ``restart=False``
    process failed. ``supervisor_options`` are :class:`Supervisor` keywords.
    """
    stop = stop_event if stop_event is not None else threading.Event()
    holder: list[Supervisor] = []

    def event(ev: SupervisorEvent) -> None:
        if on_event is not None:
            on_event(ev)
        if ev.kind in ("exited", "gave_up") and holder and holder[0].finished():
            stop.set()

    def handler(signum: int, frame: FrameType | None) -> None:
        log.info("%s received: stopping", _signal_name(signum))
        stop.set()

    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (_signal.SIGINT, _signal.SIGTERM, _signal.SIGHUP):
            previous[sig] = _signal.signal(sig, handler)
    try:
        sup = Supervisor(specs, on_event=event, **supervisor_options)
        holder.append(sup)
        sup.start()
        try:
            while not stop.wait(0.5 if on_poll is None else 0.1):
                if on_poll is not None:
                    on_poll(sup)
                if sup.finished():
                    break
        finally:
            sup.stop(stop_timeout)
        failed = [n for n in sup.names() if sup.state(n) == GAVE_UP
                  or (sup.state(n) == FINISHED and sup.returncode(n) != 0)]
        if failed:
            log.error("stopped; failed: %s", ", ".join(failed))
        return 1 if failed else 0
    finally:
        for signum, old in previous.items():
            _signal.signal(signum, old)
