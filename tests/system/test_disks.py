"""Files never lie, on a real full disk and a real read-only one; a busy endpoint; a plant
SIGSTOPped and SIGCONTed by ``--fault`` (docs/outputs.md "Files never lie", docs/deploy.md §5).

The disks are small tmpfs mounts made by the test (root only: skipped otherwise, with the
reason; always unmounted). References: the in-process engine with the same seed for the
trajectory (a lockstep run equals it to 1e-9, docs/architecture.md §1), the bytes of the old
outputs for a failed rewrite.
"""

from __future__ import annotations

import contextlib
import os
import queue
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from procs import Procs

from pac import files, wire
from pac.bus import ZenohBus, free_tcp_port, peer_config
from pac.cli import main as cli
from pac.core import scenario
from pac.deploy.run import Fault, RunConfig, run, write_model
from pac.engine.simulate import simulate
from pac.observe import recording
from pac.plant.service import read_record

pytestmark = pytest.mark.slow

TIMEOUT = 120.0  # bound on one command [s]
PAC = [sys.executable, "-m", "pac.cli"]

Mount = Callable[..., Path]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Mount]:
    """``tmpfs(size, readonly=False) -> Path``: a tmpfs of ``size`` mounted for the test."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root (CI runs the tests as root)")
    mounted: list[Path] = []

    def mount(size: str, readonly: bool = False) -> Path:
        point = tmp_path / f"disk{len(mounted)}"
        point.mkdir()
        opts = f"size={size}" + (",ro" if readonly else "")
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in reversed(mounted):
        subprocess.run(["umount", "-l", str(point)], check=False)


def fill(disk: Path, leave: int) -> None:
    """Fill ``disk`` with a file until ``leave`` bytes are free (or none)."""
    st = os.statvfs(disk)
    with contextlib.suppress(OSError), (disk / "filler").open("wb") as f:
        f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))


def pac(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*PAC, *args], capture_output=True, text=True, timeout=TIMEOUT,
                          cwd=cwd, check=False)


def last_error(proc: subprocess.CompletedProcess[str], command: str) -> str:
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith(f"pac {command}: error: "), proc.stderr[-3000:]
    return line


def test_simulate_on_a_full_disk_keeps_the_old_outputs(tmpfs: Mount, capsys) -> None:
    disk = tmpfs("4m")
    out = disk / "sim"
    args = ["simulate", "sim1", "--mc", "2", "--duration", "5", "--out", str(out)]
    assert cli.main([*args, "--seed", "0"]) == 0
    old = {n: (out / n).read_bytes() for n in ("runs.npz", "summary.json")}
    fill(disk, leave=8192)
    capsys.readouterr()

    assert cli.main([*args, "--seed", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pac simulate: error: {out / 'runs.npz'}: cannot write: "
                   f"No space left on device (ENOSPC)"]
    assert {n: (out / n).read_bytes() for n in old} == old
    assert sorted(p.name for p in out.iterdir()) == ["runs.npz", "summary.json"]


def test_a_read_only_out_is_refused_before_anything_runs(tmpfs: Mount, tmp_path: Path,
                                                         capsys) -> None:
    disk = tmpfs("1m", readonly=True)
    assert cli.main(["simulate", "sim1", "--mc", "1", "--out", str(disk / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pac simulate: error: {disk / 'o'}: --out is not writable: "
                   f"Read-only file system (EROFS)"]

    line = last_error(pac("run", "sim1", "--lockstep", "--duration", "1", "--endpoint",
                          f"tcp/127.0.0.1:{free_tcp_port()}", "--out", str(disk / "run"),
                          cwd=tmp_path), "run")
    assert line.endswith(f"{disk / 'run'}: --out is not writable: Read-only file system "
                         f"(EROFS)")

    line = last_error(pac("record", "--out", str(disk / "r.mcap"), "--duration", "5",
                          "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", cwd=tmp_path),
                      "record")
    assert line.endswith(f"{disk / 'r.mcap'}: cannot write: Read-only file system (EROFS)")


def test_run_on_a_disk_that_fills_keeps_the_ticks_written(tmpfs: Mount, tmp_path: Path
                                                          ) -> None:
    """The plant's record is streamed: the disk fills mid-run, the ticks before it are kept
    (equal to the engine's), and the error names the record."""
    disk = tmpfs("1m")
    model = tmp_path / "model.npz"  # written before the loop starts: its pages come first
    write_model(RunConfig(scenario=scenario.load("sim1").with_duration(60.0), out=tmp_path),
                model)
    page = os.statvfs(disk).f_frsize
    model_pages = -(-model.stat().st_size // page) * page
    fill(disk, leave=96 * 1024 + model_pages)  # the logs take a few pages; the record ~190 B
    out = disk / "run"                         # a tick
    proc = pac("run", "sim1", "--lockstep", "--duration", "60", "--seed", "4", "--endpoint",
               f"tcp/127.0.0.1:{free_tcp_port()}", "--out", str(out), cwd=tmp_path)
    line = last_error(proc, "run")
    record = out / "plant_record.msgpack"
    assert f"{record}: the plant could not write its record" in line
    kept = read_record(record)
    S = len(kept.arrays["t"])
    assert not kept.complete and 0 < S < 600 and f": {S} ticks kept" in line
    assert not (out / "runs.npz").exists() and not (out / "summary.json").exists()
    ref = simulate(scenario.load("sim1"), mc=1, seed=4, compare=False).arrays
    for key in ("z", "u", "x_true"):
        np.testing.assert_allclose(kept.arrays[key], ref[key][0, :S], rtol=0, atol=1e-9,
                                   err_msg=key)


def test_record_on_a_disk_that_fills_stops_at_once(tmpfs: Mount, tmp_path: Path) -> None:
    """Garbage fills a 512 kB disk through ``/pac/rejected``: ``pac record`` reports ENOSPC
    at once (well before its --duration), names the file and keeps a readable .partial."""
    disk = tmpfs("512k")
    out = disk / "rec.mcap"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs = Procs(tmp_path)
    with ZenohBus(peer_config(endpoint, listen=True)) as bus:
        tokens: queue.Queue[str] = queue.Queue()
        bus.watch_liveliness(wire.alive_expr(wire.DEFAULT_VEHICLE, wire.ROLE_RECORDER),
                             lambda key, alive: tokens.put(key) if alive else None)
        try:
            proc = procs.start("record", [*PAC, "record", "--out", str(out), "--duration",
                                          "60", "--connect", endpoint])
            tokens.get(timeout=TIMEOUT)  # subscribed (the token follows the subscriber)
            rng = np.random.default_rng(0)
            end = time.monotonic() + 30.0
            while proc.poll() is None and time.monotonic() < end:
                bus.publish(wire.measurement_key(), rng.bytes(1024))
                time.sleep(0.001)
            code = proc.wait(timeout=TIMEOUT)
        finally:
            procs.stop_all()
    err = procs.stderr("record").strip().splitlines()
    assert code == 2 and "Traceback" not in procs.stderr("record"), err[-20:]
    partial = files.partial_path(out)
    assert err[-1].startswith(f"pac record: error: {out}: recording stopped; the ")
    assert err[-1].endswith(f"kept in {partial}: No space left on device (ENOSPC)")
    assert not out.exists() and partial.is_file()
    rejected = []
    with contextlib.suppress(recording.RecordingError):  # read up to the damage
        rejected.extend(recording.read_recording(partial, kinds=("rejected",)))
    assert rejected, "the .partial holds the chunks flushed before the disk filled"


def test_a_busy_endpoint_is_one_line(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = pac("run", "sim1", "--lockstep", "--endpoint", f"tcp/127.0.0.1:{port}",
                   "--out", str(tmp_path / "run"), cwd=tmp_path)
    line = last_error(proc, "run")
    assert line == (f"pac run: error: endpoint = 'tcp/127.0.0.1:{port}': cannot listen: "
                    f"address already in use (another run or router listens there; choose "
                    f"another with --endpoint)")
    assert not (tmp_path / "run" / "logs").exists()  # no process was started


@pytest.mark.serial
def test_plant_stop_then_cont_follows_the_wall_clock(tmp_path: Path) -> None:
    """``plant:stop@2`` then ``plant:cont@3``: the SIGCONT goes 1 s of wall time after the
    SIGSTOP (lockstep: a scenario second a wall second) and the run equals the engine."""
    sc = scenario.load("sim1").with_duration(10.0)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=None, seed=2,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}",
                    faults=(Fault("plant", "stop", 2.0), Fault("plant", "cont", 3.0)))
    sim = run(cfg, timeout=TIMEOUT)  # the supervisor ends every process it started
    faults = sim.summary["loop"]["faults"]
    assert [(f["target"], f["action"]) for f in faults] == [("plant", "stop"),
                                                            ("plant", "cont")]
    assert faults[1]["sent_monotonic"] - faults[0]["sent_monotonic"] >= 1.0
    assert sim.summary["loop"]["missed_ticks"] == 0
    assert all(n == 0 for n in sim.summary["loop"]["restarts"].values())
    ref = simulate(sc, mc=1, seed=2, compare=False).arrays
    for key in ("z", "u", "x_true", "posterior"):
        np.testing.assert_allclose(sim.arrays[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
