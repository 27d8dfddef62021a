"""Processes a system test starts (``pac`` commands as real OS processes), each with its own
log files, each ended by its pid: SIGTERM, then SIGKILL if it has not gone in time."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import IO, Any


class Procs:
    """Processes of one test, by name; stdout and stderr in ``log_dir/<name>.out|err``."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[bytes]] = []

    def start(self, name: str, argv: list[str], **kw: Any) -> subprocess.Popen[bytes]:
        """Start ``argv`` in ``log_dir``; ``stdout=PIPE`` (or any Popen keyword) is honoured."""
        out = (self.log_dir / f"{name}.out").open("wb")
        err = (self.log_dir / f"{name}.err").open("wb")
        self._files += [out, err]
        proc = subprocess.Popen(argv, stdout=kw.pop("stdout", out), stderr=err,
                                cwd=self.log_dir, **kw)
        self.procs[name] = proc
        return proc

    def text(self, name: str, stream: str = "err") -> str:
        return (self.log_dir / f"{name}.{stream}").read_text(errors="replace")

    def stderr(self, name: str) -> str:
        return self.text(name, "err")

    def wait_for(self, name: str, pattern: str, timeout: float, stream: str = "err") -> str:
        """The first match of ``pattern`` in the process's output (polled, bounded)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = re.search(pattern, self.text(name, stream))
            if m:
                return m.group(0)
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"{name}: no {pattern!r} in {self.text(name, stream)[-2000:]}")

    def stop_all(self, timeout: float = 20.0) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=timeout)
            if proc.stdout is not None:
                proc.stdout.close()
        for f in self._files:
            f.close()


#: ``pac launch`` run from source by a test (``python -c LAUNCH MANIFEST --host NAME ...``).
LAUNCH = """
import argparse, sys
from pac.cli import launch
p = argparse.ArgumentParser()
launch.add_arguments(p)
sys.exit(launch.run(p.parse_args(sys.argv[1:])))
"""


def gone(pid: int) -> bool:
    """True once no process has ``pid`` (ended and reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False
