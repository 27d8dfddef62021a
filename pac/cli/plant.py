"""Run the plant service: the (simulated) vehicle and the clock of the distributed loop.

It publishes pac/<vehicle>/plant/measurement and .../truth each tick and applies the first
valid control per tick from pac/<vehicle>/fusion/*/control (docs/architecture.md §7).

examples:
  pac plant sim2 --run r1 --lockstep --wait-workers 4 --wait-fusion 1 --connect tcp/127.0.0.1:7447
  pac plant sim2 --run r1 --speed 10 --forever --listen tcp/10.231.0.1:7447
"""

from __future__ import annotations

import argparse

from pac import runtime
from pac.plant import command
from pac.plant.service import main


def add_arguments(p: argparse.ArgumentParser) -> None:
    command.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "plant")
    return main(command.config(args), runtime.stop_on_signals())
