"""Run the plant service: the (simulated) vehicle and the clock of the distributed loop.

It publishes pac/<vehicle>/plant/measurement and .../truth each tick and applies the first
valid control per tick from pac/<vehicle>/fusion/*/control (docs/architecture.md §7). With
--out DIR it writes, when the scenario is done, the same DIR/runs.npz and DIR/summary.json as
`pac run` (docs/outputs.md), which `pac figures DIR` and `pac export DIR` read.

examples:
  pac plant sim2 --run r1 --lockstep --wait-workers 4 --wait-fusion 1 --connect tcp/127.0.0.1:7447
  pac plant sim2 --run r1 --speed 10 --forever --listen tcp/10.231.0.1:7447
  pac plant sim1 --run r1 --lockstep --wait-workers 4 --wait-fusion 2 --out out/by-hand
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from pac import files, runtime
from pac.plant import command
from pac.plant.service import main
from pac.runtime import option


@dataclass(frozen=True)
class PlantOutputs:
    """What ``pac plant`` writes when the service is done (the service's own config is
    :class:`~pac.plant.service.PlantConfig`), its field with its option
    (:func:`pac.runtime.option`)."""

    #: None: no outputs, the record only if ``--record`` names one
    out: Path | None = option(
        None, "when the scenario is done, write DIR/runs.npz and DIR/summary.json as pac run "
              "does (the record goes to DIR/plant_record.msgpack unless --record is given); "
              "not with --forever", metavar="DIR")


def add_arguments(p: argparse.ArgumentParser) -> None:
    command.add_arguments(p)
    runtime.add_options(p, PlantOutputs, first=False)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "plant")
    out = PlantOutputs(**runtime.read_options(args, PlantOutputs)).out
    if out is not None:
        if args.forever:
            raise SystemExit("pac plant: error: --out with --forever: the run never ends, so "
                             "it has no outputs; give --record FILE instead")
        files.check_writable(out)  # before the loop runs
        if args.record is None:
            args.record = out / "plant_record.msgpack"
    cfg = command.config(args)
    started = time.perf_counter()
    code = main(cfg, runtime.stop_on_signals())
    if code != 0 or out is None:
        return code
    from pac.cli.summary import print_summary
    from pac.deploy.run import record_outputs

    assert cfg.record is not None
    fusion_ids = cfg.loop.fusion_ids
    loop = {"restarts": {}, "faults": [],
            "mode": runtime.pace_name(cfg.speed),
            "fusion_replicas": len(fusion_ids) if fusion_ids else cfg.wait_fusion,
            "fusion_deadline_s": None,  # the replicas' own: the plant does not know it
            "plant_deadline_s": cfg.control_deadline, "run_id": cfg.loop.run_id}
    try:
        sim = record_outputs(cfg.loop.scenario, cfg.record, out, seed=cfg.seed, loop=loop,
                             wall_s=time.perf_counter() - started)
    except RuntimeError as exc:  # stopped before the end: the record is incomplete
        print(f"pac plant: {exc}")
        return 1
    print_summary(sim.summary, str(out))
    return 0
