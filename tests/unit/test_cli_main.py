"""`pac` itself: `--version`, bare `pac`, the help's two sections (the commands a user runs,
the role commands a launcher starts), and help text on every option of every command.

Bare `pac` and `pac --help` run as the real console script (the venv's ``pac``): its exit
code and output are the contract. The rest calls :func:`pac.cli.main.main` in-process, the
function the script runs, and walks the real parser.
"""

from __future__ import annotations

import argparse
import subprocess
from importlib import metadata

import pytest
from conftest import PAC_SCRIPT

from pac.cli import main as cli

TIMEOUT_S = 120


def run_pac(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(PAC_SCRIPT), *args], capture_output=True, text=True,
                          timeout=TIMEOUT_S, check=False)


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def section(text: str, title: str) -> list[str]:
    """The command names listed under ``title:`` in the help, up to the next blank line."""
    lines = text.splitlines()
    start = lines.index(f"{title}:") + 1
    names = []
    for line in lines[start:]:
        if not line.strip():
            break
        names.append(line.split()[0])
    return names


def test_version_is_the_installed_distributions(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"pac {metadata.version('pac')}"


def test_bare_pac_prints_the_help_and_exits_0() -> None:
    """As pip does: asking for nothing is not a usage error."""
    bare, helped = run_pac(), run_pac("--help")
    assert bare.returncode == 0 and helped.returncode == 0, bare.stderr + helped.stderr
    assert bare.stdout == helped.stdout and bare.stdout.startswith("usage: pac ")
    assert "simulate" in bare.stdout and bare.stderr == ""


def test_an_unknown_command_is_still_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["nosuch"])
    assert exc.value.code == 2
    assert "invalid choice: 'nosuch'" in capsys.readouterr().err


def test_help_groups_user_commands_apart_from_role_commands(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    users = section(out, cli.USER)
    roles = section(out, cli.ROLE)
    assert {"simulate", "figures", "demo", "run", "monitor", "record", "chaos", "launch",
            "certs"} <= set(users)
    assert set(roles) == {"plant", "worker", "fusion", "router"}
    assert "started by pac run / pac launch" in cli.ROLE
    # every command is listed once, in the section of its group
    assert sorted(users + roles) == sorted(name for name, _, _ in cli.COMMANDS)
    for name, group, _ in cli.COMMANDS:
        assert name in (users if group == cli.USER else roles), name


def test_every_command_names_a_known_group() -> None:
    assert {group for _, group, _ in cli.COMMANDS} <= set(cli.GROUPS)


def test_every_option_of_every_command_has_help() -> None:
    """Positionals too; an option without help (e.g. a bare ``--wait-timeout``) fails."""
    parser = cli.build_parser()
    missing = []
    for name, sub in subparsers(parser).items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not action.help or action.help is argparse.SUPPRESS:
                missing.append(f"pac {name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing


def test_help_formats_for_every_command() -> None:
    """Each ``%(default)s`` and the like expands (argparse raises on a bad one)."""
    for name, sub in subparsers(cli.build_parser()).items():
        assert sub.format_help().startswith(f"usage: pac {name}"), name


def test_figures_takes_a_run_directory_or_a_recording() -> None:
    text = subparsers(cli.build_parser())["figures"].format_help()
    assert "SOURCE" in text and "run directory" in text and "MCAP recording" in text


@pytest.mark.parametrize("flag", ["--mc", "--seed"])
def test_simulate_defaults_come_from_the_parser(flag: str) -> None:
    """Defaults are written once: the help shows the parser's value."""
    sub = subparsers(cli.build_parser())["simulate"]
    (action,) = [a for a in sub._actions if flag in a.option_strings]
    assert action.help is not None and "%(default)s" in action.help
