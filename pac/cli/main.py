"""``pac``: the command line. Each subcommand lives in its own module ``pac.cli.<name>``,
which provides ``add_arguments(parser)`` and ``run(args) -> int``; this file only routes.

``pac`` alone prints the help and exits 0, as ``pip`` does: asking for nothing is not a usage
error (a wrong command or option still is, exit code 2)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from importlib import metadata

from pac.cli.args import CliError

#: The two sections of ``pac --help``: what a user runs, and the roles a launcher starts.
USER = "commands"
ROLE = "role commands (one per process, started by pac run / pac launch)"
GROUPS = (USER, ROLE)

#: (name, group, one-line help), one command per line; the module is ``pac.cli.<name>``,
#: imported only when its command is used or to build its parser.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("simulate", USER, "in-process Monte Carlo engine (the reference)"),
    ("scenario", USER, "show a scenario as a commented TOML file, or check one without running it"),
    ("figures", USER, "draw the paper's figures 2-11 from a run directory or an MCAP recording"),
    ("export", USER, "a run directory's data as CSV or parquet tables"),
    ("demo", USER, "Simulation II as a distributed loop, the true model's worker killed"),
    ("run", USER, "the whole loop as separate processes on loopback, supervised"),
    ("monitor", USER, "live view of a running loop (tick, heading, posterior, who is alive)"),
    ("record", USER, "record every sample of a running loop to an MCAP file"),
    ("foxglove", USER, "serve a running loop live to Foxglove (WebSocket)"),
    ("chaos", USER, "random kills, stops and partitions on a paced run; JSON report"),
    ("launch", USER, "start and supervise one host's processes from a launch manifest"),
    ("certs", USER, "make the security profile's CA and certificates (mutual TLS, ACL)"),
    ("router", ROLE, "a zenoh router, where a deployment wants one"),
    ("plant", ROLE, "the vehicle simulator and clock of the distributed loop"),
    ("worker", ROLE, "one hypothesis filter (Kalman + LQ) as its own process"),
    ("fusion", ROLE, "posterior over the live workers, adaptive control"),
)


def version() -> str:
    """The installed distribution's version (``pyproject.toml``)."""
    try:
        return metadata.version("pac")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


def command_sections() -> str:
    """The command list of ``pac --help``, one section per group."""
    width = max(len(name) for name, _, _ in COMMANDS) + 2
    sections = []
    for group in GROUPS:
        rows = [f"  {name:<{width}}{text}" for name, g, text in COMMANDS if g == group]
        sections.append(f"{group}:\n" + "\n".join(rows))
    return "\n\n".join(sections)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pac",
        usage="pac [-h] [--version] COMMAND ...",
        description=(
            "Partitioned adaptive control (Lainiotis) of AUV heading: a bank of Kalman\n"
            "filters, one per hypothesis of the moment of inertia J, weighted by Bayes' rule\n"
            "on their innovations."
        ),
        epilog=command_sections() + "\n\nRun `pac COMMAND --help` for each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"pac {version()}",
                        help="print the installed version and exit")
    # the commands are listed by the epilog, in their sections; argparse lists none itself
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                help=argparse.SUPPRESS)
    for name, group, help_text in COMMANDS:
        module = f"pac.cli.{name}"
        mod = importlib.import_module(module)
        p = sub.add_parser(
            name, prog=f"pac {name}", description=(mod.__doc__ or help_text).strip(),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_module=module, _group=group)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pac.bus.base import BusError
    from pac.core.scenario import ScenarioError
    from pac.files import OutputError

    args_list = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    if not args_list:
        parser.print_help()
        return 0
    args = parser.parse_args(args_list)
    try:
        code: int = importlib.import_module(args._module).run(args)
    except (ScenarioError, CliError, FileNotFoundError, ValueError, OutputError,
            BusError) as exc:  # a session that cannot open (a busy endpoint): one line
        print(f"pac {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code
