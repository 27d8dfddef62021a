"""The plant's command line: :func:`argv` of a :class:`PlantConfig`, and :func:`add_arguments`
and :func:`config` reading it back, all three derived from the config's fields
(:func:`pac.runtime.option`). ``pac run`` and launch manifests build the plant's command
here, ``pac plant`` parses it."""

from __future__ import annotations

import argparse

from pac import runtime
from pac.plant.service import PlantConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_role_arguments(p, PlantConfig)


def config(args: argparse.Namespace) -> PlantConfig:
    return PlantConfig(loop=runtime.loop_ref(args), **runtime.read_options(args, PlantConfig))


def argv(cfg: PlantConfig) -> list[str]:
    """``plant SCENARIO ...``: the command line :func:`config` reads back as ``cfg``."""
    return runtime.role_argv("plant", cfg)
