"""pac.deploy.supervisor and pac.deploy.orphan_guard with real processes and real signals.

Children are small Python scripts; every wait is bounded (events with timeouts, or a bounded
poll of an observable condition), and every process a test starts is ended by its pid — by the
supervisor under test, or by the test's ``finally``.
"""

from __future__ import annotations

import ctypes
import functools
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import pytest
from procs import gone

from pac.deploy import orphan_guard
from pac.deploy.supervisor import ORPHAN_GUARD, ProcessSpec, Supervisor, SupervisorEvent

REPO = Path(__file__).resolve().parents[2]

#: Child: installs SIGTERM/SIGINT handlers that leave a marker file and exit 0, then appends its
#: pid to argv[1] (so the test knows the handlers are in place) and waits (at most 60 s).
SLEEPER = """
import os, signal, sys, time
path = sys.argv[1]
def leave(sig, frame):
    with open(path + "." + signal.Signals(sig).name, "a") as f:
        f.write(f"{os.getpid()}\\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, leave)
signal.signal(signal.SIGINT, leave)
with open(path, "a") as f:
    f.write(f"{os.getpid()}\\n")
time.sleep(60)
"""

#: Child that ignores SIGTERM (needs SIGKILL), reporting readiness like SLEEPER.
STUBBORN = """
import os, signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
with open(sys.argv[1], "a") as f:
    f.write(f"{os.getpid()}\\n")
time.sleep(60)
"""


def sleeper(name: str, tmp_path: Path, script: str = SLEEPER, **kw: object) -> ProcessSpec:
    return ProcessSpec(name, (sys.executable, "-c", script, str(tmp_path / f"{name}.pid")),
                       **kw)  # type: ignore[arg-type]


def exiting(name: str, code: int, after_s: float = 0.0, **kw: object) -> ProcessSpec:
    script = f"import sys, time; time.sleep({after_s}); sys.exit({code})"
    return ProcessSpec(name, (sys.executable, "-c", script), **kw)  # type: ignore[arg-type]


def wait_until(cond: Callable[[], bool], timeout: float = 5.0, interval: float = 0.01) -> bool:
    """Poll an observable condition, at most ``timeout`` seconds."""
    end = time.monotonic() + timeout
    idle = threading.Event()
    while True:
        if cond():
            return True
        if time.monotonic() >= end:
            return False
        idle.wait(interval)


def pids_in(path: Path) -> list[int]:
    return [int(x) for x in path.read_text().split()] if path.exists() else []


def reported(tmp_path: Path, name: str, pid: int | None) -> bool:
    """The child ``name`` (SLEEPER, STUBBORN) wrote exactly ``pid``: its handlers are set."""
    return pids_in(tmp_path / f"{name}.pid") == [pid]


class Events:
    """Collects supervisor events with their arrival time; wait on them with a timeout."""

    def __init__(self) -> None:
        self.items: list[tuple[float, SupervisorEvent]] = []
        self._cond = threading.Condition()

    def __call__(self, ev: SupervisorEvent) -> None:
        with self._cond:
            self.items.append((time.monotonic(), ev))
            self._cond.notify_all()

    def of(self, kind: str, name: str | None = None) -> list[SupervisorEvent]:
        with self._cond:
            return [e for _, e in self.items if e.kind == kind and name in (None, e.name)]

    def wait(self, kind: str, name: str, count: int = 1, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.of(kind, name)) >= count, timeout)


@pytest.fixture
def events() -> Events:
    return Events()


@pytest.fixture
def subreaper() -> Iterator[None]:
    """Make this test process the reaper of orphaned descendants (PR_SET_CHILD_SUBREAPER), so
    that a killed supervisor's children become ours to reap and check."""
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_child_subreaper = 36
    assert libc.prctl(pr_set_child_subreaper, 1, 0, 0, 0) == 0
    try:
        yield
    finally:
        libc.prctl(pr_set_child_subreaper, 0, 0, 0, 0)


def reap_orphan(pid: int, timeout: float = 5.0) -> int:
    """Wait (bounded) until ``pid`` has been re-parented to us and has died; its wait status."""
    status: list[int] = []

    def reaped() -> bool:
        try:
            got, st = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:  # not (yet) our child
            return False
        if got == pid:
            status.append(st)
        return bool(status)

    assert wait_until(reaped, timeout), f"orphan {pid} still running after {timeout} s"
    return status[0]


class Lines:
    """A process's stdout lines, read on a thread (until EOF), taken with a timeout."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        self.pid = proc.pid
        self._queue: queue.Queue[str] = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self._queue.put(line)

    def next(self, timeout: float = 10.0) -> str:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no output from pid {self.pid} within {timeout} s") from None


def end(proc: subprocess.Popen[str]) -> None:
    """Kill a test-started process by pid if it is still there, and reap it."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


# --------------------------------------------------------------------------- restart


def test_sigkilled_child_is_restarted_with_a_new_pid(tmp_path: Path, events: Events) -> None:
    with Supervisor([sleeper("a", tmp_path)], backoff_initial=0.05, on_event=events) as sup:
        first = sup.pid("a")
        assert first is not None
        # the script itself reports the supervisor's pid: the guard exec'd in place
        assert wait_until(lambda: pids_in(tmp_path / "a.pid") == [first])
        assert sup.signal("a", signal.SIGKILL) == first
        assert events.wait("restarted", "a", timeout=5.0)
        second = sup.pid("a")
        assert second is not None and second != first
        assert sup.restarts("a") == 1
        assert sup.alive("a")
        (exited,) = events.of("exited", "a")
        assert (exited.pid, exited.signal, exited.returncode) == (first, signal.SIGKILL, -9)
        assert exited.delay == pytest.approx(0.05)
        assert gone(first)  # reaped by the supervisor, not left a zombie
        assert wait_until(lambda: pids_in(tmp_path / "a.pid") == [first, second])


#: A spare: reports its pid in argv[1], reads one line (an ident) on stdin, writes
#: "<pid> <ident>" to argv[1] + ".ident", then waits like SLEEPER (exits 0 on SIGTERM).
SPARE = """
import os, signal, sys, time
path = sys.argv[1]
signal.signal(signal.SIGTERM, lambda sig, frame: sys.exit(0))
with open(path, "a") as f:
    f.write(f"{os.getpid()}\\n")
os.write(int(os.environ["PAC_SPARE_READY_FD"]), b"1")
ident = sys.stdin.readline().strip()
with open(path + ".ident", "a") as f:
    f.write(f"{os.getpid()} {ident}\\n")
time.sleep(60)
"""


def test_a_spare_takes_a_killed_members_place_at_once_and_is_replaced(
        tmp_path: Path, events: Events) -> None:
    """The killed member's ident goes to the running spare's stdin, which becomes the member
    (its pid) with no back-off; a new spare starts. Without a running spare: a plain restart.
    finished() does not wait for spares."""
    specs = [sleeper("w1", tmp_path, group="w", ident="j1"),
             sleeper("w2", tmp_path, group="w", ident="j2"),
             sleeper("spare", tmp_path, script=SPARE, group="w", spare=True)]
    idents = tmp_path / "spare.pid.ident"
    with Supervisor(specs, backoff_initial=2.0, on_event=events) as sup:
        spare_pid = sup.pid("spare")
        assert spare_pid is not None
        assert wait_until(lambda: spare_pid in pids_in(tmp_path / "spare.pid"))
        first = sup.pid("w1")
        assert first is not None and sup.signal("w1", signal.SIGKILL) == first
        assert events.wait("restarted", "w1", timeout=5.0)
        assert sup.pid("w1") == spare_pid and sup.restarts("w1") == 1  # no 2 s back-off
        (exited,) = events.of("exited", "w1")
        assert exited.delay == 0.0 and gone(first)
        assert wait_until(lambda: idents.exists() and idents.read_text().split() == [
            str(spare_pid), "j1"])
        assert events.wait("started", "spare", count=2, timeout=5.0)  # a new spare
        new_spare = sup.pid("spare")
        assert new_spare is not None and new_spare != spare_pid
        assert wait_until(lambda: new_spare in pids_in(tmp_path / "spare.pid"))
        sup.signal("spare", signal.SIGKILL)  # no running spare now: w2 restarts after back-off
        assert wait_until(lambda: sup.state("spare") == "backoff")
        sup.signal("w2", signal.SIGKILL)
        assert wait_until(lambda: sup.state("w2") == "backoff")
    # a spare still starting (it never says it is ready) is not used; it keeps nothing going
    sup = Supervisor([sleeper("m", tmp_path, group="w", ident="j1"), exiting("done", 0),
                      sleeper("starting", tmp_path, group="w", spare=True)],
                     backoff_initial=2.0)
    with sup:
        assert wait_until(lambda: bool(pids_in(tmp_path / "starting.pid")))
        sup.signal("m", signal.SIGKILL)
        assert wait_until(lambda: sup.state("m") == "backoff")
        sup.set_restart("m", False)
        assert sup.wait_for("done", timeout=10.0) == 0
        assert sup.finished()


def test_backoff_doubles_up_to_the_maximum_then_gives_up(events: Events) -> None:
    sup = Supervisor([exiting("crash", 3)], backoff_initial=0.05, backoff_max=0.2,
                     max_restarts=4, stable_after=60.0, on_event=events)
    with sup:
        assert sup.wait_for("crash", timeout=10.0) == 3
        assert sup.state("crash") == "gave_up"
        assert sup.restarts("crash") == 4
    exits = events.of("exited", "crash")
    assert [e.delay for e in exits] == [0.05, 0.1, 0.2, 0.2, None]  # 0.05·2^n capped at 0.2
    assert all(e.returncode == 3 and e.signal is None for e in exits)
    (gave_up,) = events.of("gave_up", "crash")
    assert gave_up.restarts == 4
    # each restart came no earlier than its back-off
    times = {id(e): t for t, e in events.items}
    for ex, re in zip(exits, events.of("restarted", "crash"), strict=False):
        assert ex.delay is not None
        assert times[id(re)] - times[id(ex)] >= ex.delay - 0.01


def test_backoff_and_failure_count_reset_once_a_child_stays_up(events: Events) -> None:
    # dies after 0.3 s each time: longer than stable_after, so every failure is "the first"
    spec = exiting("flaky", 1, after_s=0.3)
    with Supervisor([spec], backoff_initial=0.05, backoff_max=1.0, max_restarts=1,
                    stable_after=0.2, on_event=events) as sup:
        assert events.wait("restarted", "flaky", count=3, timeout=10.0)
        assert sup.state("flaky") in ("running", "backoff")
    delays = [e.delay for e in events.of("exited", "flaky") if not e.by_stop]
    assert len(delays) >= 3 and all(d == pytest.approx(0.05) for d in delays)
    assert not events.of("gave_up", "flaky")  # max_restarts=1 counts consecutive failures


def test_exit_zero_is_finished_not_restarted(events: Events) -> None:
    specs = [exiting("done", 0), exiting("oneshot", 1, restart=False)]
    with Supervisor(specs, backoff_initial=0.01, on_event=events) as sup:
        assert sup.wait_for("done", timeout=5.0) == 0
        assert sup.wait_for("oneshot", timeout=5.0) == 1
        assert sup.state("done") == sup.state("oneshot") == "finished"
        assert sup.restarts("done") == sup.restarts("oneshot") == 0
        assert sup.finished()
        assert sup.pid("done") is None and not sup.alive("done")
    assert not events.of("restarted")


def test_wait_for_times_out_on_a_running_process(tmp_path: Path) -> None:
    with Supervisor([sleeper("a", tmp_path)]) as sup:
        assert sup.wait_for("a", timeout=0.1) is None
        assert sup.alive("a")


def test_set_restart_false_then_kill_is_for_good(tmp_path: Path, events: Events) -> None:
    with Supervisor([sleeper("a", tmp_path)], backoff_initial=0.01, on_event=events) as sup:
        sup.set_restart("a", False)
        sup.signal("a", signal.SIGKILL)
        assert sup.wait_for("a", timeout=5.0) == -signal.SIGKILL
        assert sup.state("a") == "finished" and sup.restarts("a") == 0
        with pytest.raises(ProcessLookupError, match="a is not running"):
            sup.signal("a", signal.SIGTERM)


# --------------------------------------------------------------------------- stop


def test_stop_ends_every_child_and_reaps_it(tmp_path: Path, events: Events) -> None:
    specs = [sleeper(n, tmp_path) for n in ("a", "b", "c")]
    specs.append(sleeper("stubborn", tmp_path, STUBBORN))
    sup = Supervisor(specs, on_event=events)
    sup.start()
    try:
        pids = {s.name: sup.pid(s.name) for s in specs}
        assert all(pids.values())
        for s in specs:  # signal handlers installed
            assert wait_until(functools.partial(reported, tmp_path, s.name, pids[s.name]))
    finally:
        sup.stop(timeout=0.5)
    for name, pid in pids.items():
        assert pid is not None and gone(pid), f"{name} (pid {pid}) still there"
        assert sup.state(name) == "stopped" and sup.pid(name) is None
    for name in ("a", "b", "c"):  # SIGTERM, handled: a clean exit
        assert sup.returncode(name) == 0
        assert pids_in(tmp_path / f"{name}.pid.SIGTERM") == [pids[name]]
    assert sup.returncode("stubborn") == -signal.SIGKILL  # escalated after the timeout
    assert {e.name for e in events.of("exited") if e.by_stop} == set(pids)
    sup.stop()  # idempotent
    with pytest.raises(RuntimeError):
        sup.start()


def test_stop_cancels_a_pending_restart(events: Events) -> None:
    sup = Supervisor([exiting("crash", 1)], backoff_initial=30.0, backoff_max=30.0,
                     on_event=events)
    with sup:
        assert events.wait("exited", "crash")
        assert sup.state("crash") == "backoff"
    assert sup.state("crash") == "stopped" and sup.restarts("crash") == 0


# --------------------------------------------------------------------------- output, env, specs


def test_log_dir_gets_each_process_output_and_env_is_added(tmp_path: Path) -> None:
    script = ("import os, sys; print('out', os.environ['PAC_TEST_VAR']);"
              "print('err', file=sys.stderr)")
    spec = ProcessSpec("talker", (sys.executable, "-c", script), env={"PAC_TEST_VAR": "42"})
    logs = tmp_path / "logs"
    with Supervisor([spec], log_dir=logs) as sup:
        assert sup.wait_for("talker", timeout=5.0) == 0
    text = (logs / "talker.log").read_text()
    assert text.startswith("--- ") and "start:" in text.splitlines()[0]
    assert "out 42" in text and "err" in text


# --------------------------------------------------------------------------- orphan guard


def test_orphan_guard_execs_in_place() -> None:
    proc = subprocess.Popen(
        [sys.executable, str(ORPHAN_GUARD), "--ppid", str(os.getpid()), "--",
         sys.executable, "-c", "import os; print(os.getpid())"],
        stdout=subprocess.PIPE, text=True)
    out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0 and int(out) == proc.pid


def test_orphan_guard_dies_when_its_parent_is_already_gone() -> None:
    # a --ppid that is not our pid stands for "the supervisor died before prctl"
    proc = subprocess.run(
        [sys.executable, str(ORPHAN_GUARD), "--ppid", "1", "--", sys.executable, "-c", "pass"],
        timeout=10)
    assert proc.returncode == -signal.SIGKILL


def test_orphan_guard_usage_and_missing_program(capsys: pytest.CaptureFixture[str]) -> None:
    assert orphan_guard.main(["sleep", "1"]) == 2
    assert "expected '--'" in capsys.readouterr().err
    assert orphan_guard.main(["--ppid", "x", "--", "true"]) == 2
    proc = subprocess.run([sys.executable, str(ORPHAN_GUARD), "--", "/nonexistent/pac-x"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 127 and "cannot run" in proc.stderr


# --------------------------------------------------------------------------- the supervisor dies

SUPERVISOR_SCRIPT = """
import sys, threading
from pac.deploy.supervisor import ProcessSpec, Supervisor
child = (sys.executable, "-c", "import time; time.sleep(60)")
sup = Supervisor([ProcessSpec("a", child), ProcessSpec("b", child)])
sup.start()
print(sup.pid("a"), sup.pid("b"), flush=True)
threading.Event().wait(60)
"""


def test_sigkilled_supervisor_leaves_no_child_behind(subreaper: None) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SUPERVISOR_SCRIPT], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    children: list[int] = []
    try:
        children = [int(x) for x in Lines(proc).next().split()]
        assert len(children) == 2 and not any(gone(p) for p in children)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
        for pid in children:  # PR_SET_PDEATHSIG: killed with their supervisor
            status = reap_orphan(pid)
            assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
            assert gone(pid)
    finally:
        end(proc)
        for pid in children:  # only on failure: orphans left running are ours to end
            if not gone(pid):
                os.kill(pid, signal.SIGKILL)
                reap_orphan(pid)


RUN_SUPERVISED_SCRIPT = """
import sys
from pac.deploy.supervisor import ProcessSpec, run_supervised
script, tmp = sys.argv[1], sys.argv[2]
specs = [ProcessSpec(n, (sys.executable, "-c", script, f"{tmp}/{n}.pid")) for n in ("a", "b")]
def show(ev):
    if ev.kind == "started":
        print(ev.name, ev.pid, flush=True)
sys.exit(run_supervised(specs, on_event=show))
"""


@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C"])
def test_signalled_supervisor_stops_children_cleanly(tmp_path: Path, how: str) -> None:
    proc = subprocess.Popen([sys.executable, "-c", RUN_SUPERVISED_SCRIPT, SLEEPER, str(tmp_path)],
                            cwd=REPO, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        lines = Lines(proc)
        pids = dict(lines.next().split() for _ in range(2))
        children = {name: int(pid) for name, pid in pids.items()}
        for name, pid in children.items():
            assert wait_until(functools.partial(reported, tmp_path, name, pid))
        if how == "SIGTERM":
            os.kill(proc.pid, signal.SIGTERM)
        else:  # the terminal's Ctrl-C: SIGINT to the foreground process group
            os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        for name, pid in children.items():
            assert gone(pid)
            # the children were not in the group: they got the supervisor's SIGTERM only
            assert pids_in(tmp_path / f"{name}.pid.SIGTERM") == [pid]
            assert not (tmp_path / f"{name}.pid.SIGINT").exists()
    finally:
        end(proc)
