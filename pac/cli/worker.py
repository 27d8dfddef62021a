"""Run one hypothesis-filter worker: the Kalman filter and LQ controller of hypothesis WID.

It reports its log-likelihood, control, estimate and covariance each tick on
pac/<vehicle>/worker/<WID>/report and holds the liveliness token pac/<vehicle>/alive/worker/<WID>.

With --spare instead of --id it starts as a spare: imports done, the offline sequences of
every hypothesis computed, its session open on the mesh, it waits for one line on stdin — a
hypothesis id — and becomes that worker at once (handing off from the fused state as a
restarted worker does). `pac run` and `pac launch` keep one spare per host and hand it the id
of a worker that died. Not with --secure: there a worker is named by its certificate.

examples:
  pac worker --id j1 sim2 --run r1 --connect tcp/127.0.0.1:7447
  echo j1 | pac worker --spare sim2 --run r1 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import os
import sys

from pac import runtime
from pac.cli.args import positive_float
from pac.core import scenario
from pac.deploy.supervisor import READY_FD_ENV
from pac.workers.service import WorkerConfig, main, spare_main


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", dest="wid", metavar="WID",
                     help="hypothesis id from the scenario (sim1/sim2: j1 j2 j3 j4)")
    who.add_argument("--spare", action="store_true",
                     help="start without an id and become the worker whose id arrives on "
                          "stdin (one line)")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--run", required=True, help="run id shared by every process of the loop")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length (must match the plant's)")
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    from pac.cli.args import CliError

    runtime.setup_logging(args.log_level, "worker-spare" if args.spare else f"worker-{args.wid}")
    sc = scenario.load(args.scenario, args.duration)
    if args.spare:
        if getattr(args, "secure", None) is not None:
            raise CliError("--spare with --secure: a worker's identity is its certificate, "
                           "which a spare cannot take on later; run one process per id")
        cfg = WorkerConfig(scenario=sc, wid=sc.hypothesis_ids[0], run=args.run,
                           vehicle=args.vehicle, bus=runtime.bus_config(args),
                           fusion_ids=args.fusion_ids)
        return spare_main(cfg, runtime.stop_on_signals(), read_wid, tell_ready)
    if args.wid not in sc.hypothesis_ids:
        raise CliError(f"--id {args.wid!r}: not a hypothesis of {sc.name} "
                       f"(ids: {', '.join(sc.hypothesis_ids)})")
    cfg = WorkerConfig(scenario=sc, wid=args.wid, run=args.run, vehicle=args.vehicle,
                       bus=runtime.bus_config(args), fusion_ids=args.fusion_ids)
    return main(cfg, runtime.stop_on_signals())


def tell_ready() -> None:
    """Write one byte to the supervisor's readiness pipe, if it gave one."""
    fd = os.environ.pop(READY_FD_ENV, None)
    if fd is not None:
        os.write(int(fd), b"1")
        os.close(int(fd))


def read_wid() -> str | None:
    """The first line on stdin, stripped; None at end of file or for an empty line."""
    line = sys.stdin.readline().strip()
    return line or None
