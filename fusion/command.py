"""A fusion replica's command line: :func:`argv` of a :class:`FusionConfig`, and
:func:`add_arguments` and :func:`config` reading it back. ``pac run`` and launch manifests build
replicas' commands here, ``pac fusion`` parses them."""

from __future__ import annotations

import argparse

from pac import runtime
from pac.fusion.service import LOCKSTEP_REPORTS_DEADLINE, FusionConfig, deadline_error


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", required=True, dest="fid", metavar="FID", help="replica id, e.g. a")
    p.add_argument("--deadline", type=runtime.positive_float, default=None, metavar="SECONDS",
                   help=f"wait for the live workers' reports of a tick at most this long "
                        f"(default: half of dt / speed in real time, below which it must be; "
                        f"{LOCKSTEP_REPORTS_DEADLINE:g} s with --lockstep)")
    p.add_argument("--startup-wait", type=runtime.positive_float,
                   default=FusionConfig.startup_wait, metavar="SECONDS",
                   help="wait this long to see every worker before announcing (default "
                        "%(default)g)")
    runtime.add_pace_arguments(
        p, lockstep_help="the plant runs in lockstep: a tick waits for its reports until the "
                         "deadline",
        speed_help="the plant runs in real time, X times faster than dt: a tick still open "
                   "when a newer measurement is in is closed at once (fusion never falls "
                   "behind)")
    runtime.add_stats_argument(p)
    runtime.add_loop_arguments(p)


def config(args: argparse.Namespace) -> FusionConfig:
    """ValueError for a real-time deadline at or above the tick period dt / speed."""
    loop = runtime.loop_ref(args)
    speed = runtime.pace(args)
    why = deadline_error(args.deadline, loop.scenario.dt, speed)
    if why is not None:
        raise ValueError(f"--deadline {args.deadline:g}: {why}")
    return FusionConfig(loop=loop, fid=args.fid, deadline=args.deadline,
                        startup_wait=args.startup_wait, speed=speed, stats=args.stats)


def argv(cfg: FusionConfig) -> list[str]:
    """``fusion --id FID SCENARIO ...``: what :func:`config` reads back as ``cfg``."""
    runtime.check_no_option(cfg, "state_queries_per_s", "a replica's command line")
    opts = [] if cfg.deadline is None else ["--deadline", repr(cfg.deadline)]
    if cfg.startup_wait != FusionConfig.startup_wait:
        opts += ["--startup-wait", repr(cfg.startup_wait)]
    opts += runtime.pace_argv(cfg.speed)
    opts += [] if cfg.stats is None else ["--stats", str(cfg.stats)]
    return ["fusion", "--id", cfg.fid, *runtime.loop_argv(cfg.loop, opts)]
