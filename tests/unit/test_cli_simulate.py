"""`pac` command line: help, user errors (exit 2, one line naming the field), and
`pac simulate` writing the output contract of docs/architecture.md §6.

The console script is run as a real subprocess (the venv's ``pac``) where the exit code and
stderr of the process are the contract (a refusal, and the outputs written); pac.cli.main is
called in-process elsewhere.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from conftest import PAC_SCRIPT

from pac.cli import main as cli

TIMEOUT_S = 120


def run_pac(*args: str, cwd=None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(PAC_SCRIPT), *args], capture_output=True, text=True,
                          timeout=TIMEOUT_S, cwd=cwd, check=False)


def test_pac_script_exists():
    assert PAC_SCRIPT.is_file(), f"{PAC_SCRIPT}: install the project into the venv (pip -e .)"


def test_main_help_in_process(capsys):
    """`pac simulate --help` (`pac --help` as the real script: test_cli_main.py)."""
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "SCENARIO" in out
    for flag in ("--mc", "--seed", "--out", "--duration", "--figures"):
        assert flag in out, flag


def test_no_command_prints_the_help(capsys):
    assert cli.main([]) == 0
    assert capsys.readouterr().out.startswith("usage: pac ")


def test_bad_scenario_file_exit_2_one_line_naming_field(write_scenario, tmp_path):
    path = write_scenario({"dt": -0.1})
    proc = run_pac("simulate", str(path), "--mc", "1", "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("pac simulate: error:")
    assert "'dt'" in lines[0] and "-0.1" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("overrides", "field"),
    [({"plant": {"Jx": 1.0}}, "plant.Jx"), ({"noise": {"R": 0.0}}, "noise.R")],
)
def test_bad_scenario_in_process(write_scenario, tmp_path, capsys, overrides, field):
    path = write_scenario(overrides)
    code = cli.main(["simulate", str(path), "--mc", "1", "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0]


def test_unknown_scenario_name_exit_2(capsys, tmp_path):
    assert cli.main(["simulate", "nosuch", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and len(err.strip().splitlines()) == 1


def test_bad_mc_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "sim1", "--mc", "0"])
    assert exc.value.code == 2
    assert "--mc" in capsys.readouterr().err


def test_simulate_writes_outputs(tmp_path):
    out = tmp_path / "out"
    proc = run_pac("simulate", "sim1", "--mc", "3", "--duration", "5", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "inprocess"
    assert (summary["scenario"], summary["mc"], summary["steps"], summary["seed"]) == (
        "sim1", 3, 50, 0)
    with np.load(out / "runs.npz") as data:
        assert data["u"].shape == (3, 50)
        assert data["posterior"].shape == (3, 50, 4)
        np.testing.assert_allclose(data["posterior"].sum(axis=-1), 1.0, rtol=1e-12)
    assert "inprocess" in proc.stdout and str(out) in proc.stdout


def test_simulate_in_process_seed_is_reproducible(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert cli.main(["simulate", "sim2", "--mc", "2", "--duration", "3", "--seed", "9",
                         "--out", str(d), "--no-compare"]) == 0
    capsys.readouterr()
    with np.load(a / "runs.npz") as da, np.load(b / "runs.npz") as db:
        np.testing.assert_array_equal(da["u"], db["u"])
    assert json.loads((a / "summary.json").read_text())["seed"] == 9


@pytest.mark.parametrize("command", [name for name, _, _ in cli.COMMANDS])
def test_every_subcommand_help_explains_itself(command: str, capsys: pytest.CaptureFixture[str]
                                               ) -> None:
    """`pac COMMAND --help` exits 0 and shows the command's own description and options."""
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"pac {command}" in out and "--help" in out
    assert len(out.splitlines()) > 5
