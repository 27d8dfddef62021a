"""Run a fusion replica: the posterior over the live workers and the adaptive control.

It publishes u(k) = sum_i p_i u_i(k) on pac/<vehicle>/fusion/<FID>/control and serves its fused
state on pac/<vehicle>/fusion/<FID>/state. Run two or more for a hot standby.

Give it the plant's pace, in the plant's options: --lockstep, or --speed X (the default, as
for `pac plant`: real time at speed 1). In real time --deadline must be below the tick period
dt / speed, or fusion falls behind the plant for good after a burst of late reports: such a
deadline is refused (docs/deploy.md §5).

examples:
  pac fusion --id a sim2 --run r1 --deadline 0.05 --connect tcp/127.0.0.1:7447
  pac fusion --id a sim2 --run r1 --lockstep --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from pac import runtime
from pac.fusion import command
from pac.fusion.service import main


def add_arguments(p: argparse.ArgumentParser) -> None:
    command.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, f"fusion-{args.fid}")
    return main(command.config(args), runtime.stop_on_signals())
