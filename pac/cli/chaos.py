"""A chaos run: the distributed loop paced in real time while random workers are killed
(SIGKILL: the supervisor restarts them), hung (SIGSTOP, SIGCONT after a hold shorter than the
2 s link lease) and cut off (SIGSTOP for longer than the lease: the peers drop the link and
its liveliness token, which emulates a network partition on one host), at random times drawn
from --seed, for --minutes of wall time (the scenario lasts minutes x 60 x speed seconds).

Writes DIR/report.json: ticks, missed ticks, exclusions (ticks x workers), rejoins and their
latency from the alive mask, restarts, posterior sanity, and the rms heading error against
the command compared with the fault-free in-process engine for the same seed. DIR/run holds
the run's docs/architecture.md §6 outputs and the processes' logs.

examples:
  pac chaos sim2 --minutes 1 --seed 3 --out out/chaos1
  pac chaos sim2 --minutes 10 --seed 1 --rate 12 --out out/chaos-soak
  pac chaos sim1 --minutes 2 --kinds kill,partition --endpoint tcp/127.0.0.1:7450
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pac import runtime
from pac.core import scenario
from pac.deploy.chaos import ChaosConfig, describe
from pac.deploy.chaos import run as run_chaos

#: Where a chaos run writes when --out is not given: ``out/chaos-<scenario>``.
DEFAULT_OUT = "out/chaos-{}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """:class:`ChaosConfig`'s options, in its fields' order (``--out``: its default from the
    scenario)."""
    for f, opt in runtime.options(ChaosConfig):
        if f.name == "out":
            p.add_argument("--out", metavar=opt.metavar,
                           help=f"{opt.help} (default {DEFAULT_OUT.format('<scenario>')})")
        else:
            runtime.add_option(p, ChaosConfig, f.name)


def config_from_args(args: argparse.Namespace) -> ChaosConfig:
    fields = runtime.read_options(args, ChaosConfig)
    out = args.out or DEFAULT_OUT.format(scenario.load(fields["scenario"]).name)
    return ChaosConfig(out=Path(out), **fields)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("INFO", "chaos")
    cfg = config_from_args(args)
    stop = runtime.stop_on_signals()
    result = run_chaos(cfg, stop=stop)
    for line in describe(result.report):
        print(line)
    print(f"  report: {cfg.out / 'report.json'}")
    return 0
