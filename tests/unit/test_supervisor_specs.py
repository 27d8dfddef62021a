"""pac.deploy.supervisor without a process: its specs' and names' errors, a stop before any
start, and the log line of an exit. Its children, restarts and signals are
tests/system/test_supervisor.py.
"""

from __future__ import annotations

import signal

import pytest

from pac.deploy.supervisor import ProcessSpec, Supervisor, SupervisorEvent

#: A child that is never started: every test here stops, or fails, before a start.
CHILD = ("true",)


def test_stop_before_start_is_a_no_op() -> None:
    sup = Supervisor([ProcessSpec("a", CHILD)])
    sup.stop()
    assert sup.state("a") == "stopped" and sup.pid("a") is None


def test_spec_and_name_errors() -> None:
    with pytest.raises(ValueError, match=r"ProcessSpec\.name"):
        ProcessSpec("bad name", CHILD)
    with pytest.raises(ValueError, match=r"ProcessSpec\.argv of 'x'"):
        ProcessSpec("x", ())
    with pytest.raises(ValueError, match="the string"):
        ProcessSpec("x", "sleep 1")  # type: ignore[arg-type]
    assert ProcessSpec("x", ["a", "b"]).argv == ("a", "b")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="a spare needs a group"):
        ProcessSpec("s", CHILD, spare=True)
    with pytest.raises(ValueError, match=r"ProcessSpec\.ident of 'm'"):
        ProcessSpec("m", CHILD, group="w")
    with pytest.raises(ValueError, match="duplicate process names \\['a'\\]"):
        Supervisor([ProcessSpec("a", CHILD), ProcessSpec("a", CHILD)])
    sup = Supervisor([ProcessSpec("a", CHILD)])
    with pytest.raises(KeyError, match="no process named 'zz'"):
        sup.pid("zz")


def test_an_exit_a_spare_covers_says_so_not_a_restart_delay() -> None:
    """Reference: the take-over path (a ready spare, no back-off): the log line must not claim
    a restart in 0.00 s."""
    killed = -signal.SIGKILL
    spare = SupervisorEvent("exited", "worker-j4", 41, killed, signal.SIGKILL, 0, 0.0,
                            by_spare=True)
    backoff = SupervisorEvent("exited", "worker-j4", 41, killed, signal.SIGKILL, 0, 0.5)
    assert spare.describe() == "worker-j4 (pid 41) killed by SIGKILL; a ready spare takes its place"
    assert backoff.describe() == "worker-j4 (pid 41) killed by SIGKILL; restarting in 0.50 s"
