"""Run one hypothesis-filter worker: the Kalman filter and LQ controller of hypothesis WID.

It reports its log-likelihood, control, estimate and covariance each tick on
pac/<vehicle>/worker/<WID>/report and holds the liveliness token pac/<vehicle>/alive/worker/<WID>.

example:
  pac worker --id j1 sim2 --run r1 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from pac import scenario, service
from pac.commands.simulate import positive_float
from workers.service import WorkerConfig, main


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", required=True, dest="wid", metavar="WID",
                   help="hypothesis id from the scenario (sim1/sim2: j1 j2 j3 j4)")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--run", required=True, help="run id shared by every process of the loop")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length (must match the plant's)")
    service.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    service.setup_logging(args.log_level, f"worker-{args.wid}")
    sc = scenario.load(args.scenario, args.duration)
    if args.wid not in sc.hypothesis_ids:
        from pac.cli import CliError

        raise CliError(f"--id {args.wid!r}: not a hypothesis of {sc.name} "
                       f"(ids: {', '.join(sc.hypothesis_ids)})")
    cfg = WorkerConfig(scenario=sc, wid=args.wid, run=args.run, vehicle=args.vehicle,
                       bus=service.bus_config(args), fusion_ids=args.fusion_ids)
    return main(cfg, service.stop_on_signals())
