"""``pac``: the command line. Each subcommand lives in its own module, which provides
``add_arguments(parser)`` and ``run(args) -> int``; this file only routes."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: (name, module, one-line help). Modules are imported only when their command is used,
#: or to build its parser.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("simulate", "pac.commands.simulate", "in-process Monte Carlo engine (the reference)"),
    ("figures", "pac.commands.figures", "draw the paper's figures 2-11 from a run directory"),
    ("demo", "pac.commands.demo",
     "the main job: Simulation II as a distributed loop, a worker killed part-way"),
    ("run", "pac.commands.run", "the whole loop as separate processes on loopback, supervised"),
    ("monitor", "pac.commands.monitor",
     "live view of a running loop (tick, heading, posterior, who is alive)"),
    ("record", "pac.commands.record", "record every sample of a running loop to an MCAP file"),
    ("chaos", "pac.commands.chaos",
     "random worker kills, stops and emulated partitions on a paced run; JSON report"),
    ("launch", "pac.commands.launch",
     "start and supervise one host's processes from a launch manifest"),
    ("certs", "pac.commands.certs",
     "make the security profile's CA and certificates (mutual TLS, access control)"),
    ("router", "pac.commands.router", "a zenoh router, where a deployment wants one"),
    ("plant", "pac.commands.plant", "the vehicle simulator and clock of the distributed loop"),
    ("worker", "pac.commands.worker", "one hypothesis filter (Kalman + LQ) as its own process"),
    ("fusion", "pac.commands.fusion", "posterior over the live workers, adaptive control"),
)


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pac",
        description=(
            "Partitioned adaptive control (Lainiotis) of AUV heading: a bank of Kalman filters, "
            "one per hypothesis of the moment of inertia J, weighted by Bayes' rule on their "
            "innovations. Run `pac COMMAND --help` for each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module, help_text in COMMANDS:
        mod = importlib.import_module(module)
        p = sub.add_parser(
            name, help=help_text, description=(mod.__doc__ or help_text).strip(),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pac.scenario import ScenarioError

    args = build_parser().parse_args(argv)
    try:
        code: int = importlib.import_module(args._module).run(args)
    except (ScenarioError, CliError, FileNotFoundError, ValueError) as exc:
        print(f"pac {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    # `python -m pac.cli` (how the supervisor starts processes) runs this file as __main__:
    # use the pac.cli module's main, whose CliError is the one the commands raise.
    from pac.cli import main as pac_main

    sys.exit(pac_main())
