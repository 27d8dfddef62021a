"""Run a fusion replica: the posterior over the live workers and the adaptive control.

It publishes u(k) = sum_i p_i u_i(k) on pac/<vehicle>/fusion/<FID>/control and serves its fused
state on pac/<vehicle>/fusion/<FID>/state. Run two or more for a hot standby.

In real time --deadline must be below the plant's tick period dt / speed, or fusion falls
behind the plant for good after a burst of late reports. This process does not know the
plant's speed, so it cannot check that; `pac run` and launch manifests (`pac launch`), which
know both, refuse such a deadline.

example:
  pac fusion --id a sim2 --run r1 --deadline 0.05 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from pac import runtime
from pac.cli.args import positive_float
from pac.core import scenario
from pac.fusion.service import FusionConfig, main


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", required=True, dest="fid", metavar="FID", help="replica id, e.g. a")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--run", required=True, help="run id shared by every process of the loop")
    p.add_argument("--deadline", type=positive_float, default=0.5, metavar="SECONDS",
                   help="wait for the live workers' reports of a tick at most this long "
                        "(default %(default)s; with --speed it must be below dt / speed)")
    p.add_argument("--startup-wait", type=positive_float, default=5.0, metavar="SECONDS",
                   help="wait this long to see every worker before announcing (default 5)")
    p.add_argument("--speed", type=positive_float, default=None, metavar="X",
                   help="the plant runs in real time, X times faster than dt: a tick still "
                        "open when a newer measurement is in is closed at once (fusion never "
                        "falls behind). Default: lockstep (ticks wait for their reports)")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length (must match the plant's)")
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, f"fusion-{args.fid}")
    sc = scenario.load(args.scenario, args.duration)
    if args.speed is not None and args.deadline >= sc.dt / args.speed:
        from pac.cli.args import CliError
        raise CliError(f"--deadline {args.deadline:g}: in real time it must be below the tick "
                       f"period dt / speed = {sc.dt:g} / {args.speed:g} = "
                       f"{sc.dt / args.speed:g} s")
    cfg = FusionConfig(scenario=sc, fid=args.fid, run=args.run, vehicle=args.vehicle,
                       bus=runtime.bus_config(args), deadline=args.deadline,
                       startup_wait=args.startup_wait, fusion_ids=args.fusion_ids,
                       realtime=args.speed is not None)
    return main(cfg, runtime.stop_on_signals())
