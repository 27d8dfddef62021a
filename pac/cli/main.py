"""``pac``: the command line. Each subcommand lives in its own module, which provides
``add_arguments(parser)`` and ``run(args) -> int``; this file only routes."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from pac.cli.args import CliError

#: (name, module, one-line help). Modules are imported only when their command is used,
#: or to build its parser.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("simulate", "pac.cli.simulate", "in-process Monte Carlo engine (the reference)"),
    ("figures", "pac.cli.figures", "draw the paper's figures 2-11 from a run directory"),
    ("demo", "pac.cli.demo",
     "the main job: Simulation II as a distributed loop, a worker killed part-way"),
    ("run", "pac.cli.run", "the whole loop as separate processes on loopback, supervised"),
    ("monitor", "pac.cli.monitor",
     "live view of a running loop (tick, heading, posterior, who is alive)"),
    ("record", "pac.cli.record", "record every sample of a running loop to an MCAP file"),
    ("foxglove", "pac.cli.foxglove", "serve a running loop live to Foxglove (WebSocket)"),
    ("chaos", "pac.cli.chaos",
     "random worker kills, stops and emulated partitions on a paced run; JSON report"),
    ("launch", "pac.cli.launch",
     "start and supervise one host's processes from a launch manifest"),
    ("certs", "pac.cli.certs",
     "make the security profile's CA and certificates (mutual TLS, access control)"),
    ("router", "pac.cli.router", "a zenoh router, where a deployment wants one"),
    ("plant", "pac.cli.plant", "the vehicle simulator and clock of the distributed loop"),
    ("worker", "pac.cli.worker", "one hypothesis filter (Kalman + LQ) as its own process"),
    ("fusion", "pac.cli.fusion", "posterior over the live workers, adaptive control"),
)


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
    from pac.core.scenario import ScenarioError

    args = build_parser().parse_args(argv)
    try:
        code: int = importlib.import_module(args._module).run(args)
    except (ScenarioError, CliError, FileNotFoundError, ValueError) as exc:
        print(f"pac {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code

