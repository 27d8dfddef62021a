"""Run the whole loop as separate OS processes on this machine: a plant, the workers (one
process per hypothesis, or K with --hypotheses-per-worker K: a large bank's default) and the
fusion replicas, over Zenoh on loopback (explicit links, linear in the bank;
the hub on --endpoint a router), supervised (a killed worker is restarted). Writes
DIR/summary.json and DIR/runs.npz (docs/architecture.md §6, engine "distributed", with the
alive mask and loop statistics) and the processes' logs in DIR/logs.

In --lockstep mode with no fault it reproduces `pac simulate --mc 1` with the same seed.
Faults are real signals to real pids: --fault TARGET:ACTION@SECONDS with TARGET a process
name (plant, worker-j1 or worker-j1c1..j1c8 for a process of several, fusion-a, router with
a router) and ACTION kill | kill-for-good | stop |
cont | term. A bad fault, or a real-time deadline at or above the tick period dt / speed, is
refused before any process starts (exit code 2).

examples:
  pac run sim1 --lockstep --seed 3 --out out/run1
  pac run sim2 --speed 5 --fault worker-j4:kill@45 --out out/run2 --figures
  pac monitor --connect tcp/127.0.0.1:7447      # watch it from another terminal
  pac run sim1 --lockstep --external j2          # j2 is yours: docs/worker.md
  pac run big.toml --hypotheses-per-worker 8     # a 64-bank in 8 worker processes
  pac certs --out certs && pac run sim1 --lockstep --secure certs --endpoint tls/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pac import runtime
from pac.cli.summary import print_summary
from pac.core import scenario
from pac.deploy.run import Fault, RunConfig
from pac.deploy.run import run as run_loop
from pac.engine.progress import progress_bar
from pac.fusion import service as fusion_service
from pac.plant import service as plant_service
from pac.plant.service import REALTIME_DEADLINE_TICKS
from pac.runtime import positive_float, positive_int
from pac.workers import command as worker_command


def fault(text: str) -> Fault:
    try:
        return Fault.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_run_arguments(p: argparse.ArgumentParser, *, default_speed: float) -> None:
    p.add_argument("--seed", type=int, default=0, help="noise seed (default %(default)s)")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="override the scenario's length")
    p.add_argument("--endpoint", default=runtime.DEFAULT_ENDPOINT, metavar="EP",
                   help="endpoint the run's mesh listens on (default %(default)s)")
    runtime.add_pace_arguments(p, lockstep_help="as fast as the loop goes, deterministic",
                               speed_help="real time, X times faster than dt",
                               default=default_speed)
    p.add_argument("--fusion", type=positive_int, default=2, metavar="N",
                   help="fusion replicas (hot standby; default %(default)s)")
    p.add_argument("--fusion-deadline", type=positive_float, metavar="SECONDS",
                   help=f"fusion waits for reports this long (default "
                        f"{fusion_service.LOCKSTEP_REPORTS_DEADLINE:g} s lockstep, the service's "
                        f"half a tick real time; real time: below the tick)")
    p.add_argument("--plant-deadline", type=positive_float, metavar="SECONDS",
                   help=f"plant waits for u(k) this long (default "
                        f"{plant_service.LOCKSTEP_CONTROL_DEADLINE:g} s lockstep, the service's "
                        f"{REALTIME_DEADLINE_TICKS:g} tick real time)")
    p.add_argument("--spares", type=int, default=1, metavar="N",
                   help="spare worker processes kept ready (imports done, session open); a "
                        "killed worker's id goes to one at once and a new spare starts "
                        "(default %(default)s; 0: restart the worker afresh; none with --secure)")
    p.add_argument("--fault", type=fault, action="append", default=[],
                   metavar="TARGET:ACTION@S", help="inject a real fault (repeatable)")
    p.add_argument("--figures", action="store_true", help="also write figures 2-11 as PNG")
    p.add_argument("--secure", type=Path, metavar="DIR", default=None,
                   help="security profile: mutual TLS and access control with the "
                        "certificates of DIR (`pac certs --out DIR`); the endpoint must be "
                        f"tls/HOST:PORT (default with --secure {runtime.SECURE_DEFAULT_ENDPOINT})")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--out", metavar="DIR", help="output directory (default out/run-<scenario>)")
    add_run_arguments(p, default_speed=runtime.DEFAULT_SPEED)
    p.add_argument("--hypotheses-per-worker", type=positive_int, default=None, metavar="K",
                   help="hypotheses each worker process hosts on its one session (default: 1 "
                        f"for a bank of at most {worker_command.ONE_PER_PROCESS_UP_TO}, else "
                        f"about {worker_command.PROCESSES_PER_CORE} processes per core; 1 with "
                        "--secure or a moving bank); a killed process takes its K out of the "
                        "posterior until it is back")
    p.add_argument("--external", action="append", default=[], metavar="WID",
                   help="leave hypothesis WID to an outside worker (repeatable): the run "
                        "starts everything else, prints the run id, endpoint and keys, and "
                        "the plant waits for it (docs/worker.md)")


def config_from_args(args: argparse.Namespace, out: str) -> RunConfig:
    sc = scenario.load(args.scenario, args.duration)
    endpoint = args.endpoint
    if args.secure is not None and endpoint == runtime.DEFAULT_ENDPOINT:
        endpoint = runtime.SECURE_DEFAULT_ENDPOINT  # --endpoint not given: its tls twin
    return RunConfig(
        scenario=sc, out=Path(out), seed=args.seed, endpoint=endpoint,
        lockstep=args.lockstep, speed=args.speed, fusion=args.fusion,
        fusion_deadline=args.fusion_deadline, plant_deadline=args.plant_deadline,
        faults=tuple(args.fault), secure=args.secure, spares=args.spares,
        external=tuple(getattr(args, "external", ())),
        hypotheses_per_worker=getattr(args, "hypotheses_per_worker", None),
    )


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("INFO", "run")
    out = args.out or f"out/run-{scenario.load(args.scenario).name}"
    cfg = config_from_args(args, out)
    stop = runtime.stop_on_signals()
    steps = cfg.scenario.steps
    with progress_bar(f"{cfg.scenario.name}: distributed run", total=steps) as bar:
        on_tick = None if bar is None else (lambda k: bar(k + 1, steps))
        sim = run_loop(cfg, stop=stop, on_tick=on_tick)
    print_summary(sim.summary, out)
    if args.figures:
        from pac.engine.figures import write_figures

        for path in write_figures(sim.arrays, sim.summary, out):
            print(f"  figure {path}")
    return 0
