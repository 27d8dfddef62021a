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
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

from pac import runtime
from pac.cli.summary import print_summary
from pac.deploy.run import RunConfig
from pac.deploy.run import run as run_loop
from pac.engine.progress import progress_bar

#: Where a run writes when --out is not given: ``out/run-<scenario>``.
DEFAULT_OUT = "out/run-{}"


def add_run_arguments(p: argparse.ArgumentParser, defaults: Mapping[str, Any] | None = None,
                      skip: Collection[str] = ()) -> None:
    """The options of :class:`RunConfig`'s fields (but ``skip``; ``defaults``: the command's
    own), as ``pac run`` and ``pac demo`` take them."""
    runtime.add_options(p, RunConfig, first=False, defaults=defaults, skip=skip)


def add_arguments(p: argparse.ArgumentParser) -> None:
    out = runtime.option_of(RunConfig, "out")
    p.add_argument("--out", metavar=out.metavar,
                   help=f"{out.help} (default {DEFAULT_OUT.format('<scenario>')})")
    add_run_arguments(p)
    p.add_argument("--figures", action="store_true", help="also write figures 2-11 as PNG")


def config_from_args(args: argparse.Namespace, out: str | None) -> RunConfig:
    """The run :func:`add_run_arguments` parsed, writing to ``out`` (None: the scenario's
    :data:`DEFAULT_OUT`); with --secure and no --endpoint, on the profile's default endpoint
    (:func:`pac.runtime.default_endpoint`)."""
    fields = runtime.read_options(args, RunConfig)
    if fields["endpoint"] == runtime.DEFAULT_ENDPOINT:
        fields["endpoint"] = runtime.default_endpoint(fields["secure"] is not None)
    return RunConfig(out=Path(out or DEFAULT_OUT.format(fields["scenario"].name)), **fields)


def argv(cfg: RunConfig) -> list[str]:
    """``run SCENARIO --out DIR ...``: what :func:`config_from_args` reads back as ``cfg``, but
    for what each run draws afresh (its run id, its ports)."""
    return ["run", "--out", str(cfg.out), *runtime.options_argv(cfg, first=False)]


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("INFO", "run")
    cfg = config_from_args(args, args.out)
    out = str(cfg.out)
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
