"""Exec wrapper that ties a child's life to its supervisor's: the child dies when the
supervisor dies, even when the supervisor is killed with SIGKILL and cannot clean up.

    python -m pac.deploy.orphan_guard [--ppid PID] -- PROGRAM [ARG]...

sets ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (Linux) and then replaces itself with PROGRAM by
``os.execvp`` — same pid, so the supervisor's pid for the child is PROGRAM's pid. The death
signal survives ``execve`` (except into a set-uid program).

This is the thread-safe alternative to ``subprocess.Popen(preexec_fn=...)``, which may deadlock
when the parent has threads. Two caveats of the kernel's mechanism:

* the signal fires when the *thread* that forked the child exits, not the process: spawn from a
  thread that lives as long as the supervisor (:mod:`pac.deploy.supervisor` spawns from its monitor
  thread, which ends only after every child is reaped);
* the parent may die between ``fork`` and ``prctl``. With ``--ppid PID`` (the supervisor's pid)
  the guard checks ``getppid()`` after ``prctl`` and, if it has already been re-parented, kills
  itself with SIGKILL — exactly what the death signal would have done. Without ``--ppid`` it can
  only detect re-parenting to pid 1.

Exit status if PROGRAM cannot be started: 127 (not found / not executable), like a shell.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Sequence

#: <linux/prctl.h>
PR_SET_PDEATHSIG = 1

USAGE = "usage: python -m pac.deploy.orphan_guard [--ppid PID] -- PROGRAM [ARG]..."


class GuardUsageError(ValueError):
    """The guard's own command line is malformed."""


def parse(argv: Sequence[str]) -> tuple[int | None, list[str]]:
    """``(expected parent pid or None, program argv)`` from the guard's arguments."""
    args = list(argv)
    ppid: int | None = None
    if args[:1] == ["--ppid"]:
        if len(args) < 2:
            raise GuardUsageError("--ppid needs a value")
        try:
            ppid = int(args[1])
        except ValueError:
            raise GuardUsageError(f"--ppid: expected a pid, got {args[1]!r}") from None
        args = args[2:]
    if args[:1] != ["--"]:
        raise GuardUsageError(f"expected '--' before the program, got {args[:1]!r}")
    program = args[1:]
    if not program:
        raise GuardUsageError("no program given after '--'")
    return ppid, program


def set_parent_death_signal(sig: int = signal.SIGKILL) -> None:
    """``prctl(PR_SET_PDEATHSIG, sig)`` for the calling process; OSError if the kernel
    refuses. Not Linux: does nothing (no such mechanism)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    prctl = libc.prctl
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong,
                      ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    if prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        ppid, program = parse(sys.argv[1:] if argv is None else argv)
    except GuardUsageError as exc:
        print(f"orphan_guard: {exc}\n{USAGE}", file=sys.stderr)
        return 2
    set_parent_death_signal(signal.SIGKILL)
    parent = os.getppid()
    orphaned = parent != ppid if ppid is not None else parent == 1
    if orphaned:
        # the supervisor died before prctl took effect: do what the death signal would have
        os.kill(os.getpid(), signal.SIGKILL)
    try:
        os.execvp(program[0], program)
    except OSError as exc:
        print(f"orphan_guard: cannot run {program[0]!r}: {exc}", file=sys.stderr)
        return 127
    return 127  # not reached: execvp does not return


if __name__ == "__main__":
    sys.exit(main())
