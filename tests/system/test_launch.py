"""``pac launch`` for real: the CLI as a module (what launched command lines run) and a launched
host supervised and stopped. The manifest itself (parsing, command lines, --dry-run) is
tests/unit/test_manifest.py.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import pytest
from procs import LAUNCH, gone

from pac.bus import free_tcp_ports

REPO = Path(__file__).resolve().parents[2]


def test_pac_cli_runs_as_a_module() -> None:
    # launched command lines are `python -m pac.cli ...`
    proc = subprocess.run([sys.executable, "-m", "pac.cli", "--help"], capture_output=True,
                          text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0 and "usage: pac" in proc.stdout



EVENT_RE = re.compile(r"INFO (?P<name>[\w-]+) \(pid (?P<pid>\d+)\) (?P<kind>started|restarted)")


def _until(cond: Any, timeout: float) -> bool:
    end, idle = time.monotonic() + timeout, threading.Event()
    while not cond():
        if time.monotonic() >= end:
            return False
        idle.wait(0.02)
    return True


@pytest.mark.slow
def test_launch_supervises_a_real_host_and_stops_cleanly(tmp_path: Path) -> None:
    """One host running the whole loop (real services, real zenoh on loopback; its hub, plant
    and replica each on a port of their own): a SIGKILLed
    worker is taken over by the host's spare, which becomes it (its pid) while a new spare
    starts; SIGTERM stops everything, exit 0, no process left."""
    port, plant_port, fusion_port = free_tcp_ports(3)
    (tmp_path / "solo.toml").write_text(f"""
[scenario]
name = "sim1"
run = "solo"
speed = 20.0
[hosts.solo]
address = "127.0.0.1"
listen = "tcp/127.0.0.1:{port}"
plant = true
fusion = ["a"]
workers = ["j1", "j2", "j3", "j4"]
ports = [{plant_port}, {fusion_port}]
""")
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, str(tmp_path / "solo.toml"),
                             "--host", "solo", "--log-dir", str(logs)],
                            cwd=REPO, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()

    def read(stream: IO[str]) -> None:
        for line in stream:
            lines.put(line)

    assert proc.stderr is not None
    reader = threading.Thread(target=read, args=(proc.stderr,), daemon=True)
    reader.start()
    pids: dict[str, list[int]] = {}

    def expect(name: str, kind: str, timeout: float = 20.0) -> int:
        end = time.monotonic() + timeout
        while True:
            try:
                line = lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no '{name} ... {kind}' from pac launch") from None
            m = EVENT_RE.search(line)
            if m:
                pids.setdefault(m["name"], []).append(int(m["pid"]))
                if (m["name"], m["kind"]) == (name, kind):
                    return int(m["pid"])

    def log_has(name: str, text: str) -> bool:
        path = logs / f"{name}.log"
        return path.exists() and text in path.read_text()

    try:
        for name in ("router", "plant", "fusion-a", "worker-j1", "worker-j2", "worker-j3",
                     "worker-j4", "spare-1"):
            expect(name, "started")
        assert _until(lambda: log_has("worker-j2", "up, run solo"), 20.0)
        assert _until(lambda: log_has("spare-1", "spare worker up"), 20.0)
        os.kill(pids["worker-j2"][0], signal.SIGKILL)  # fault: by pid
        new = expect("worker-j2", "restarted")
        assert new == pids["spare-1"][0]  # the spare became worker j2
        assert _until(lambda: log_has("worker-j2", "spare pid"), 5.0)
        assert _until(lambda: log_has("spare-1", "worker j2 (J="), 20.0)  # it took over
        expect("spare-1", "started")  # and a new spare is up
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        reader.join(timeout=10)  # EOF once pac launch is gone
        assert proc.stderr is not None
        proc.stderr.close()
    every = [pid for ps in pids.values() for pid in ps]
    assert len(every) == 10 and all(gone(pid) for pid in every)
