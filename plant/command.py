"""The plant's command line: :func:`argv` of a :class:`PlantConfig`, and :func:`add_arguments`
and :func:`config` reading it back. ``pac run`` and launch manifests build the plant's command
here, ``pac plant`` parses it."""

from __future__ import annotations

import argparse
from pathlib import Path

from pac import runtime
from pac.plant.service import LOCKSTEP_CONTROL_DEADLINE, REALTIME_DEADLINE_TICKS, PlantConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=PlantConfig.seed,
                   help="noise seed (run 0 of pac simulate)")
    runtime.add_pace_arguments(
        p, lockstep_help="publish z(k+1) as soon as u(k) is in (deterministic)",
        speed_help="real time, X times faster than dt")
    p.add_argument("--deadline", type=runtime.positive_float, default=None, metavar="SECONDS",
                   help=f"wait for u(k) at most this long (default: "
                        f"{LOCKSTEP_CONTROL_DEADLINE:g} s lockstep, {REALTIME_DEADLINE_TICKS:g} "
                        f"dt / speed real time)")
    p.add_argument("--forever", action="store_true",
                   help="after the scenario, keep the vehicle on its last command until stopped")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="stream the applied trajectory to FILE, tick by tick (msgpack frames: "
                        "docs/outputs.md), and the loop statistics to FILE's .json")
    p.add_argument("--wait-workers", type=int, default=0, metavar="N",
                   help="before tick 0 wait until N of the bank's workers answer a readiness "
                        "probe")
    p.add_argument("--wait-fusion", type=int, default=0, metavar="N",
                   help="... and N fusion replicas (of --fusion-ids if given) have heard "
                        "every one of them")
    p.add_argument("--wait-timeout", type=runtime.positive_float,
                   default=PlantConfig.wait_timeout, metavar="SECONDS",
                   help="... for at most this long, then start without the missing ones "
                        "(default %(default)s)")
    runtime.add_loop_arguments(p)


def config(args: argparse.Namespace) -> PlantConfig:
    return PlantConfig(
        loop=runtime.loop_ref(args), seed=args.seed, speed=runtime.pace(args),
        deadline=args.deadline, forever=args.forever, record=args.record,
        wait_workers=args.wait_workers, wait_fusion=args.wait_fusion,
        wait_timeout=args.wait_timeout)


def argv(cfg: PlantConfig) -> list[str]:
    """``plant SCENARIO ...``: the command line :func:`config` reads back as ``cfg``."""
    runtime.check_no_option(cfg, "commands_per_s", "the plant's command line")
    opts = ["--seed", str(cfg.seed)]
    opts += runtime.pace_argv(cfg.speed)
    opts += [] if cfg.deadline is None else ["--deadline", repr(cfg.deadline)]
    opts += ["--forever"] if cfg.forever else []
    opts += [] if cfg.record is None else ["--record", str(cfg.record)]
    opts += ["--wait-workers", str(cfg.wait_workers)] if cfg.wait_workers else []
    opts += ["--wait-fusion", str(cfg.wait_fusion)] if cfg.wait_fusion else []
    if cfg.wait_timeout != PlantConfig.wait_timeout:
        opts += ["--wait-timeout", repr(cfg.wait_timeout)]
    return ["plant", *runtime.loop_argv(cfg.loop, opts)]
