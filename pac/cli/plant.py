"""Run the plant service: the (simulated) vehicle and the clock of the distributed loop.

It publishes pac/<vehicle>/plant/measurement and .../truth each tick and applies the first
valid control per tick from pac/<vehicle>/fusion/*/control (docs/architecture.md §7).

examples:
  pac plant sim2 --run r1 --lockstep --wait-workers 4 --wait-fusion 1 --connect tcp/127.0.0.1:7447
  pac plant sim2 --run r1 --speed 10 --forever --listen tcp/10.231.0.1:7447
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pac import runtime
from pac.cli.args import positive_float
from pac.core import scenario
from pac.plant.service import PlantConfig, main


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--run", required=True, help="run id shared by every process of the loop")
    p.add_argument("--seed", type=int, default=0, help="noise seed (run 0 of pac simulate)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="publish z(k+1) as soon as u(k) is in (deterministic)")
    mode.add_argument("--speed", type=positive_float, default=1.0,
                      help="real time, X times faster than dt (default 1)")
    p.add_argument("--deadline", type=positive_float, default=None, metavar="SECONDS",
                   help="wait for u(k) at most this long (default: 2 s lockstep, 0.9 dt / speed "
                        "real time)")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length")
    p.add_argument("--forever", action="store_true",
                   help="after the scenario, keep the vehicle on its last command until stopped")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="write the applied trajectory (npz) and loop statistics (json)")
    p.add_argument("--wait-workers", type=int, default=0, metavar="N",
                   help="before tick 0 wait until N of the bank's workers answer a readiness "
                        "probe")
    p.add_argument("--wait-fusion", type=int, default=0, metavar="N",
                   help="... and N fusion replicas (of --fusion-ids if given) have heard "
                        "every one of them")
    p.add_argument("--wait-timeout", type=positive_float, default=30.0, metavar="SECONDS")
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "plant")
    sc = scenario.load(args.scenario, args.duration)
    cfg = PlantConfig(
        scenario=sc, run=args.run, seed=args.seed, vehicle=args.vehicle,
        bus=runtime.bus_config(args), lockstep=args.lockstep, speed=args.speed,
        deadline=args.deadline, forever=args.forever, record=args.record,
        wait_workers=args.wait_workers, wait_fusion=args.wait_fusion,
        wait_timeout=args.wait_timeout, fusion_ids=args.fusion_ids,
    )
    return main(cfg, runtime.stop_on_signals())
