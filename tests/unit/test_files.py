"""Files never lie, and local input is bounded (docs/outputs.md "Files never lie",
docs/scenarios.md "Bounds").

The writers' temporary-and-rename helper (``pac.files``), the plant's streamed record read
back, a write that fails (``/dev/full``: every write is ENOSPC), and each bad local input
refused up front by the command line in one line naming the field and its value.
"""

from __future__ import annotations

import errno
import io
import json
import os
import re
from pathlib import Path

import messages
import msgpack
import numpy as np
import pytest

from pac import files, wire
from pac.cli import main as cli
from pac.core import scenario
from pac.deploy.run import endpoint_error, fault_time
from pac.engine import outputs
from pac.engine.simulate import check_memory, memory_estimate, simulate
from pac.plant.service import (
    LATENCY_WINDOW,
    RECORD_VERSION,
    TrajectoryRecorder,
    read_record,
)

SC = scenario.load("sim1")


def one_line_error(capsys: pytest.CaptureFixture[str], command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"pac {command}: error: "), err
    return err[0]


# --------------------------------------------------------------------------- pac.files


def test_a_failed_rewrite_keeps_the_old_pair_and_names_the_path(tmp_path: Path) -> None:
    sim = simulate(SC.with_duration(2.0), mc=1, seed=0, compare=False)
    outputs.write(tmp_path, sim.arrays, sim.summary)
    old = {n: (tmp_path / n).read_bytes() for n in ("runs.npz", "summary.json")}

    with pytest.raises(files.OutputError) as exc:
        with files.replacing_all([tmp_path / "runs.npz", tmp_path / "summary.json"]) as (a, b):
            a.write_bytes(b"new")
            with b.open("wb"):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert str(exc.value) == (f"{tmp_path / 'summary.json'}: cannot write: "
                              f"No space left on device (ENOSPC)")
    assert exc.value.errno == errno.ENOSPC
    assert {n: (tmp_path / n).read_bytes() for n in old} == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs.npz", "summary.json"]


def test_check_writable_names_the_option_and_the_path(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(files.OutputError, match=r"--out is not writable: .*\(ENOTDIR\)"):
        files.check_writable(blocker / "out")
    assert files.check_writable(tmp_path / "new" / "dir").is_dir()


def test_private_files_are_0600_from_the_first_byte(tmp_path: Path) -> None:
    path = files.write_bytes(tmp_path / "k.key", b"secret", mode=0o600)
    assert path.read_bytes() == b"secret" and path.stat().st_mode & 0o777 == 0o600


# --------------------------------------------------------------------------- the plant record


def fusion_control(k: int, post: dict[str, float]) -> wire.FusionControl:
    return messages.fusion_control(
        k, 0.1 * k, run="r", posterior=post, x=(float(k), 0.5, 1.0 / 3.0), rejected=k % 2,
        missing=tuple(w for w in SC.hypothesis_ids if w not in post))


def feed(rec: TrajectoryRecorder, n: int) -> None:
    for k in range(n):
        c = None if k == 2 else fusion_control(k, {"j1": 0.1 + 1e-3 * k, "j2": 0.9 - 1e-3 * k})
        rec.add(k, 0.1 * k, (0.5 * k + 1e-12,), 10.0, np.array([0.5 * k, np.pi, -1e-300]),
                SC.J_nominal, c, 0.1 * k, None if c is None else 0.01 * k, 100.0 + k)


def test_the_streamed_record_reads_back_every_value_exactly(tmp_path: Path) -> None:
    """Reference: the values fed, by hand (msgpack keeps float64 bit for bit)."""
    rec = TrajectoryRecorder(SC, tmp_path / "r.msgpack")
    feed(rec, 5)
    rec.close(np.array([1.0, 2.0, 3.0]))
    back = read_record(tmp_path / "r.msgpack")
    a = back.arrays
    assert back.complete
    np.testing.assert_array_equal(a["x_final"], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(a["z"], 0.5 * np.arange(5) + 1e-12)
    np.testing.assert_array_equal(a["x_true"][:, 1], np.pi)
    np.testing.assert_array_equal(a["x_true"][:, 2], -1e-300)
    np.testing.assert_array_equal(a["posterior"][4], [0.1 + 4e-3, 0.9 - 4e-3, 0.0, 0.0])
    np.testing.assert_array_equal(a["x_hat"][4], [4.0, 0.5, 1.0 / 3.0])
    np.testing.assert_array_equal(a["missed"], [False, False, True, False, False])
    np.testing.assert_array_equal(a["fusion_rejected"], [0, 1, 0, 1, 0])
    assert np.isnan(a["latency_s"][2]) and a["latency_s"][4] == 0.04
    assert list(a["applied_fid"]) == ["a", "a", "", "a", "a"]


def test_a_record_cut_short_keeps_the_ticks_before_the_cut(tmp_path: Path) -> None:
    path = tmp_path / "r.msgpack"
    rec = TrajectoryRecorder(SC, path)
    feed(rec, 4)
    rec.close()  # no end frame: the plant did not finish
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # the last frame half written, as on a full disk
    back = read_record(path)
    assert not back.complete and "x_final" not in back.arrays
    np.testing.assert_array_equal(back.arrays["t"], 0.1 * np.arange(3))


def test_a_full_disk_stops_the_record_at_once_and_names_the_path() -> None:
    rec = TrajectoryRecorder(SC, Path("/dev/full"))  # every write: ENOSPC
    assert rec.error is not None and rec.error.errno == errno.ENOSPC
    assert str(rec.error).startswith("/dev/full: record stopped: No space left on device")
    feed(rec, 3)  # the loop goes on; the latencies are kept for the summary
    assert rec.latencies.n == 2


def test_without_a_path_the_recorder_keeps_a_bounded_window() -> None:
    rec = TrajectoryRecorder(SC)
    n = LATENCY_WINDOW + 10
    for k in range(n):
        rec.add(k, 0.0, (0.0,), 0.0, np.zeros(3), 1.0, fusion_control(0, {"j1": 1.0}), 0.0,
                float(k), 0.0)
    assert rec.latencies.window().size == LATENCY_WINDOW and rec.latencies.max == n - 1
    with pytest.raises(ValueError, match=r"TrajectoryRecorder\.path: None"):
        rec.arrays()


def test_a_file_that_is_not_a_record_is_named(tmp_path: Path) -> None:
    path = tmp_path / "x.msgpack"
    path.write_bytes(msgpack.packb({"format": "other"}))
    with pytest.raises(ValueError, match=re.escape(f"{path}: not a plant record")):
        read_record(path)


@pytest.mark.parametrize("version", [2, 4, None, "3"])
def test_a_record_of_another_version_is_refused_naming_it(tmp_path: Path,
                                                          version: object) -> None:
    """The reader reads RECORD_VERSION (3) alone: a record of version 2 (no n, parameters,
    paper, initial in its header), a later one, none or a string is refused, the error
    naming the field and its value."""
    path = tmp_path / "r.msgpack"
    rec = TrajectoryRecorder(SC, path)
    feed(rec, 2)
    rec.close()
    frames = list(msgpack.Unpacker(io.BytesIO(path.read_bytes()), raw=False))
    assert frames[0]["version"] == RECORD_VERSION == 3
    assert read_record(path).arrays["t"].size == 2
    header = {**frames[0], "version": version}
    if version is None:
        del header["version"]
    path.write_bytes(b"".join(msgpack.packb(f) for f in [header, *frames[1:]]))
    with pytest.raises(ValueError, match=re.escape(
            f"{path}: plant record 'version' = {version!r}: this pac reads version 3")):
        read_record(path)


# --------------------------------------------------------------------------- bad local input


@pytest.mark.parametrize(("overrides", "parts"), [
    ({"duration": 1e9}, ["'duration' = 1000000000.0", "1e+10 ticks", "at most 1000000 ticks"]),
    ({"dt": 1e-300}, ["'duration' = 20.0", "2e+301 ticks", "at most 1000000 ticks"]),
    ({"noise": {"Q": 1e308}}, ["'noise.Q' = 1e+308", "<= 10000"]),
    ({"noise": {"R": 1e-300}}, ["'noise.R' = 1e-300", ">= 1e-09"]),
])
def test_scenario_check_refuses_in_one_line(write_scenario, capsys, overrides, parts) -> None:
    path = write_scenario(overrides)
    assert cli.main(["scenario", "check", str(path)]) == 2
    line = one_line_error(capsys, "scenario")
    assert all(p in line for p in parts), line


def test_a_duration_override_is_bounded_too(capsys, tmp_path: Path) -> None:
    assert cli.main(["simulate", "sim1", "--duration", "1e9", "--out", str(tmp_path)]) == 2
    assert "at most 1000000 ticks" in one_line_error(capsys, "simulate")


def test_simulate_refuses_what_cannot_fit_and_says_how_much(capsys, tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert cli.main(["simulate", "sim1", "--mc", "100000000", "--out", str(out)]) == 2
    line = one_line_error(capsys, "simulate")
    need = memory_estimate(SC, 100_000_000)
    assert "mc = 100000000: 100000000 runs x 600 ticks x 4 hypotheses" in line
    assert f"about {need / 1e9:.3g} GB" in line and "GB is available" in line
    assert not (out / "runs.npz").exists()


def test_check_memory_compares_the_estimate_with_what_is_available() -> None:
    need = memory_estimate(SC, 10)
    assert need == 20 * 10 * 600 * (4 + 18)
    check_memory(SC, 10, available=need)
    with pytest.raises(ValueError, match="mc = 10: "):
        check_memory(SC, 10, available=need - 1)


def test_an_out_that_is_a_file_is_refused_before_the_engine_runs(capsys, tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["simulate", "sim1", "--mc", "1", "--out", str(blocker)]) == 2
    line = one_line_error(capsys, "simulate")
    assert f"{blocker}: --out is not writable" in line
    assert blocker.read_text() == "x"


def test_a_busy_endpoint_is_one_line_naming_it() -> None:
    from pac.bus import BusError

    exc = BusError("cannot listen on tcp/127.0.0.1:7447: address already in use (another "
                   "process listens there)")
    assert endpoint_error("tcp/127.0.0.1:7447", exc) == (
        "endpoint = 'tcp/127.0.0.1:7447': cannot listen: address already in use (another "
        "run or router listens there; choose another with --endpoint)")


# --------------------------------------------------------------------------- fault clock


def test_fault_time_follows_the_wall_clock_while_the_plant_is_stopped() -> None:
    assert fault_time(50, 0.1, None, 123.0, 1.0) == 5.0
    # stopped at tick 50 (5 s) at monotonic 100: 1.5 wall seconds later
    assert fault_time(50, 0.1, (5.0, 100.0), 101.5, 1.0) == 6.5
    assert fault_time(50, 0.1, (5.0, 100.0), 101.5, 2.0) == 8.0  # real time x2
    assert fault_time(50, 0.1, (5.0, 100.0), 99.0, 1.0) == 5.0
    # a stop due at 5.0 s sent when the plant was at tick 51 (lockstep runs ahead of the
    # supervisor's polling), or a tick heard after it: the stopped clock runs from 5.0 s
    assert fault_time(52, 0.1, (5.0, 100.0), 100.9, 1.0) == pytest.approx(5.9)


def test_summary_json_written_through_the_helper_is_complete(tmp_path: Path) -> None:
    files.write_text(tmp_path / "s.json", json.dumps({"a": 1}))
    assert json.loads((tmp_path / "s.json").read_text()) == {"a": 1}
    assert not files.partial_path(tmp_path / "s.json").exists()
