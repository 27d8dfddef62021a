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
from pac.deploy.chaos import KINDS, ChaosConfig, describe
from pac.deploy.chaos import run as run_chaos
from pac.deploy.run import RunConfig
from pac.runtime import positive_float, positive_int


def kinds(text: str) -> tuple[str, ...]:
    out = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in out if k not in KINDS]
    if not out or bad:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of "
                                         f"{','.join(KINDS)}, got {text!r}")
    return out


def hold(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX seconds, got {text!r}") from None
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 0 < MIN <= MAX, got {text!r}")
    return lo, hi


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ChaosConfig()
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    p.add_argument("--minutes", type=positive_float, default=d.minutes,
                   help="wall-clock length of the loop (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed,
                   help="noise and fault-schedule seed (default %(default)s)")
    p.add_argument("--out", metavar="DIR", help="output directory (default out/chaos-<scenario>)")
    p.add_argument("--rate", type=positive_float, default=d.rate_per_min, metavar="PER_MIN",
                   help="mean faults per minute of wall time (default %(default)s)")
    p.add_argument("--kinds", type=kinds, default=d.kinds, metavar="K[,K...]",
                   help=f"fault kinds among {','.join(KINDS)} (default all)")
    p.add_argument("--speed", type=positive_float, default=d.speed,
                   help=f"{runtime.option_of(RunConfig, 'speed').help} (default %(default)s)")
    p.add_argument("--fusion", type=positive_int, default=d.fusion, metavar="N",
                   help="fusion replicas (default %(default)s)")
    p.add_argument("--fusion-deadline", type=positive_float, default=d.fusion_deadline,
                   metavar="SECONDS", help="fusion waits for reports this long (default "
                                           "%(default)s)")
    p.add_argument("--plant-deadline", type=positive_float, default=d.plant_deadline,
                   metavar="SECONDS", help="plant waits for u(k) this long (default "
                                           "%(default)s)")
    p.add_argument("--stop-hold", type=hold, default=d.stop_hold, metavar="MIN:MAX",
                   help="seconds a hung worker stays stopped (default "
                        f"{d.stop_hold[0]:g}:{d.stop_hold[1]:g})")
    p.add_argument("--partition-hold", type=hold, default=d.partition_hold, metavar="MIN:MAX",
                   help="seconds an emulated partition lasts (default "
                        f"{d.partition_hold[0]:g}:{d.partition_hold[1]:g})")
    p.add_argument("--max-concurrent", type=positive_int, default=d.max_concurrent,
                   metavar="N", help="workers faulted at once, at most (default %(default)s)")
    endpoint = runtime.option_of(RunConfig, "endpoint")
    p.add_argument("--endpoint", default=d.endpoint, metavar=endpoint.metavar,
                   help=endpoint.help)


def config_from_args(args: argparse.Namespace) -> ChaosConfig:
    out = args.out or f"out/chaos-{scenario.load(args.scenario).name}"
    return ChaosConfig(
        scenario=args.scenario, minutes=args.minutes, seed=args.seed, out=Path(out),
        rate_per_min=args.rate, kinds=args.kinds, speed=args.speed, fusion=args.fusion,
        fusion_deadline=args.fusion_deadline, plant_deadline=args.plant_deadline,
        stop_hold=args.stop_hold, partition_hold=args.partition_hold,
        max_concurrent=args.max_concurrent, endpoint=args.endpoint,
    )


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("INFO", "chaos")
    cfg = config_from_args(args)
    stop = runtime.stop_on_signals()
    result = run_chaos(cfg, stop=stop)
    for line in describe(result.report):
        print(line)
    print(f"  report: {cfg.out / 'report.json'}")
    return 0
