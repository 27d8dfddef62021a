"""Telemetry on a real loop: `pac monitor` and `pac record` as processes (docs/architecture.md
§7). The in-memory tests of the same parts are tests/unit/test_telemetry_view.py.

A real loop (plant, four workers, one fusion replica as separate processes, real zenoh on a
free loopback port):

* lockstep: a recorder and an observer in this process record the whole run; the recording
  is valid MCAP with a measurement and a control for every tick, and
  ``recording_to_arrays`` rebuilds the plant's own ``--record`` exactly (reference: the
  plant's record, written from the controls it applied);
* real time: ``pac monitor --plain --duration 2`` prints lines with an advancing tick, and a
  ``pac record`` process stopped by SIGINT leaves a finished MCAP file;
* no loop: a real ``pac monitor`` on a port where nothing listens says it is waiting.

Every wait is bounded (queues and process waits with timeouts); every process started is
ended by its pid in a ``finally``; every zenoh session is closed by a ``with`` block.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np
import pytest
from conftest import PAC_SCRIPT
from mcap.reader import make_reader
from procs import Procs  # tests/procs.py

from pac import wire
from pac.bus import ZenohBus, free_tcp_port, loopback_config
from pac.cli.main import COMMANDS
from pac.observe import recording
from pac.observe.telemetry import Observer
from pac.plant.service import read_record

V = wire.DEFAULT_VEHICLE
RUN = "r1"
WIDS = ("j1", "j2", "j3", "j4")
MEAS, TRUTH = wire.measurement_key(V), wire.truth_key(V)
CTRL_A = wire.fusion_control_key(V, "a")


# ---------------------------------------------------------------------------------------------
# a real loop


RUNNER = """import argparse, importlib, sys
mod = importlib.import_module(sys.argv[1])
p = argparse.ArgumentParser(); mod.add_arguments(p)
sys.exit(mod.run(p.parse_args(sys.argv[2:])))"""


def pac_command(name: str) -> list[str]:
    """``pac NAME`` once the CLI routes it, else the command module run directly."""
    if any(c[0] == name for c in COMMANDS):
        return [str(PAC_SCRIPT), name]
    return [sys.executable, "-c", RUNNER, f"pac.cli.{name}"]




@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


def start_bank(procs: Procs, endpoint: str, duration: str, *pace: str) -> None:
    """sim1's workers and replica a; ``pace``: the plant's (``--lockstep`` or ``--speed X``)."""
    for w in WIDS:
        procs.start(f"worker-{w}", [str(PAC_SCRIPT), "worker", "--id", w, "sim1", "--run", RUN,
                                    "--duration", duration, "--connect", endpoint])
    procs.start("fusion-a", [str(PAC_SCRIPT), "fusion", "--id", "a", "sim1", "--run", RUN,
                             "--duration", duration, *pace, "--connect", endpoint])


@pytest.mark.slow
def test_lockstep_loop_recording_matches_the_plants_record(tmp_path: Path,
                                                          procs: Procs) -> None:
    """The recorder (and an observer) in this process are the mesh's hub: the plant's first
    and only configured link is to them, so their subscriptions reach the plant before it
    learns of any worker, hence before tick 0 — no sample of the run can be missed."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "loop.mcap"
    duration = "5"
    with ZenohBus(loopback_config(port, listen=True)) as bus:
        rec = recording.Recorder(bus, recording.RecordingWriter(out, vehicle=V)).start()
        obs = Observer(bus, V).start()
        try:
            plant = procs.start("plant", [
                str(PAC_SCRIPT), "plant", "sim1", "--run", RUN, "--lockstep",
                "--duration", duration, "--wait-workers", "4", "--wait-fusion", "1",
                "--connect", endpoint, "--record", str(tmp_path / "rec.msgpack")])
            start_bank(procs, endpoint, duration, "--lockstep")
            S = 50  # 5 s at dt = 0.1
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                rec.pump(0.05)
                obs.pump(0.0)
                counts = rec.writer.counts
                if (plant.poll() is not None and counts.get(MEAS, 0) >= S
                        and counts.get(CTRL_A, 0) >= S):
                    break
            assert plant.poll() == 0, procs.stderr("plant")
            obs.pump(0.0)
        finally:
            rec.close()
            obs.close()
    assert rec.dropped == 0

    ref = read_record(tmp_path / "rec.msgpack").arrays
    stats = json.loads((tmp_path / "rec.json").read_text())
    assert len(ref["z"]) == S

    # a valid MCAP file: a measurement for every tick and a control for every tick
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {c.topic for c in summary.channels.values()}
    assert {MEAS, TRUTH, CTRL_A} | {wire.worker_report_key(V, w) for w in WIDS} <= topics
    ticks: dict[str, list[int]] = {MEAS: [], CTRL_A: []}
    for e in recording.read_recording(out):
        if e.topic in ticks:
            ticks[e.topic].append(e.data["k"])
    assert sorted(ticks[MEAS]) == list(range(S))
    assert sorted(set(ticks[CTRL_A])) == list(range(S))

    # rebuilt arrays equal the plant's own record (exactly, up to 1e-12)
    arrays, summ = recording.recording_to_arrays(out, "sim1")
    for key in ("z", "u", "posterior", "x_true", "x_hat"):
        np.testing.assert_allclose(arrays[key][0], ref[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(arrays["alive"], ref["alive"])
    np.testing.assert_array_equal(arrays["missed"], ref["missed"])
    np.testing.assert_allclose(arrays["t"], ref["t"], rtol=0, atol=1e-12)
    assert summ["u_desired_known"] and summ["hypotheses"][0]["id"] == "j1"
    assert summ["missed_ticks"] == stats["missed_ticks"] == 0

    # the observer saw the same loop
    view = obs.view
    assert view.tick == S - 1 and view.run == RUN
    assert view.missed_ticks == stats["missed_ticks"]
    assert view.judged_ticks == S - 1  # the last tick has no next measurement
    assert view.rejected_total == 0
    posterior = {h.wid: h.posterior for h in view.hypothesis_order()}
    assert list(posterior) == list(WIDS)
    np.testing.assert_allclose(np.array([posterior[w] for w in WIDS], dtype=float),
                               ref["posterior"][-1], rtol=0, atol=1e-12)
    assert view.u == ref["u"][-1]
    assert view.heading == ref["x_true"][-1, 0]


class Lines:
    """Lines of a stream read by a thread into a queue (bounded waits on it)."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.queue: queue.Queue[str | None] = queue.Queue()
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[bytes]) -> None:
        for raw in stream:
            self.queue.put(raw.decode(errors="replace").rstrip("\n"))
        self.queue.put(None)

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)
        assert not self._thread.is_alive()

    def all(self, timeout: float) -> list[str]:
        """Every line until the stream closes (or ``timeout``)."""
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.queue.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                return self.lines
            if line is None:
                return self.lines
            self.lines.append(line)


@pytest.mark.serial
@pytest.mark.slow
def test_monitor_and_record_on_a_real_time_loop(tmp_path: Path, procs: Procs) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.start("plant", [str(PAC_SCRIPT), "plant", "sim1", "--run", RUN, "--speed", "5",
                          "--forever", "--duration", "2", "--wait-workers", "4",
                          "--wait-fusion", "1", "--listen", endpoint])
    start_bank(procs, endpoint, "2", "--speed", "5")
    out = tmp_path / "rt.mcap"
    with ZenohBus(loopback_config(port, listen=False)) as bus, Observer(bus, V) as obs:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and (obs.view.tick or 0) < 5:
            obs.pump(0.1)
        assert (obs.view.tick or 0) >= 5, procs.stderr("plant")
        record = procs.start("record", [*pac_command("record"), "--out", str(out),
                                        "--scenario", "sim1", "--connect", endpoint])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not obs.view.alive_ids("recorder"):
            obs.pump(0.1)
        assert obs.view.alive_ids("recorder"), procs.stderr("record")
        mon = procs.start("monitor", [*pac_command("monitor"), "--plain", "--duration", "2",
                                      "--connect", endpoint], stdout=subprocess.PIPE)
        assert mon.stdout is not None
        reader = Lines(mon.stdout)
        lines = reader.all(timeout=60)
        assert mon.wait(timeout=30) == 0, procs.stderr("monitor")
        reader.join(timeout=10)
        record.send_signal(signal.SIGINT)
        assert record.wait(timeout=30) == 0, procs.stderr("record")
        obs.pump(0.0)
        assert obs.view.is_alive("plant", "plant")

    # monitor: one line per second and a last one, the tick advancing (after a line saying it
    # waits, if its first second passed before the first measurement reached it)
    lines = [s for s in lines if not s.startswith("waiting for a loop at ")]
    ticks = [int(m.group(1)) for m in (re.match(r"k=(\d+) ", s) for s in lines) if m]
    assert len(ticks) == len(lines) >= 2, lines
    assert ticks[-1] > ticks[0] >= 5, lines
    assert "workers=4/4" in lines[-1] and "fusion=a" in lines[-1], lines[-1]
    assert "plant=up" in lines[-1]

    # record: a finished MCAP file with contiguous measurements and the scenario attached
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    measured = [e.data["k"] for e in recording.read_recording(out) if e.topic == MEAS]
    assert len(measured) >= 10
    assert measured == list(range(measured[0], measured[0] + len(measured)))
    assert recording.recording_metadata(out)["dropped"] == "0"
    sc = recording.recording_scenario(out)
    assert sc is not None and sc.name == "sim1"
    arrays, summ = recording.recording_to_arrays(out)
    assert summ["first_tick"] == measured[0] and summ["steps"] == len(measured)
    # a fused tick's posterior sums to 1; a fallback tick (no report by the real-time
    # deadline, docs/protocol.md §6.4) names no hypothesis, and the arrays say so
    fused = ~arrays["missed"] & ~arrays["fallback"]
    np.testing.assert_allclose(arrays["posterior"][0, fused].sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_array_equal(arrays["posterior"][0, arrays["fallback"]], 0.0)
    assert not arrays["alive"][arrays["fallback"]].any()
    assert not summ["u_desired_known"]  # it did not start at tick 0


def test_pac_monitor_with_no_loop_says_it_is_waiting() -> None:
    """A real `pac monitor` connecting to a free port, where nothing listens: every line says
    it waits for a loop there, and it ends by itself after --duration."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.run([*pac_command("monitor"), "--plain", "--duration", "1", "--connect",
                           endpoint], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines, proc.stderr
    assert all(line == f"waiting for a loop at {endpoint} … (no measurement yet)"
               for line in lines), lines
