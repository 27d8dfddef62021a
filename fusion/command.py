"""A fusion replica's command line: :func:`argv` of a :class:`FusionConfig`, and
:func:`add_arguments` and :func:`config` reading it back, all three derived from the config's
fields (:func:`pac.runtime.option`). ``pac run`` and launch manifests build replicas' commands
here, ``pac fusion`` parses them."""

from __future__ import annotations

import argparse

from pac import runtime
from pac.fusion.service import FusionConfig, deadline_error


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_role_arguments(p, FusionConfig)


def config(args: argparse.Namespace) -> FusionConfig:
    """ValueError for a real-time deadline at or above the tick period dt / speed."""
    cfg = FusionConfig(loop=runtime.loop_ref(args), **runtime.read_options(args, FusionConfig))
    why = deadline_error(cfg.deadline, cfg.loop.scenario.dt, cfg.speed)
    if why is not None:
        raise ValueError(f"--deadline {cfg.deadline:g}: {why}")
    return cfg


def argv(cfg: FusionConfig) -> list[str]:
    """``fusion --id FID SCENARIO ...``: what :func:`config` reads back as ``cfg``."""
    return runtime.role_argv("fusion", cfg)
