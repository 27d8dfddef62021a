"""A worker's command line: :func:`argv` of a :class:`WorkerConfig` (``--id WID``, with
``--theta J=…,C=…`` for a hypothesis outside the scenario's grid, or ``--spare``), and
:func:`add_arguments` and :func:`config` reading it back. ``pac run`` and launch manifests
build workers' commands here, ``pac worker`` parses them."""

from __future__ import annotations

import argparse

from pac import runtime
from pac.workers.service import (
    WorkerConfig,
    own_hypothesis,
    parse_join_tick,
    parse_theta,
    theta_text,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", dest="wid", metavar="WID",
                     help="hypothesis id from the scenario (sim1/sim2: j1 j2 j3 j4)")
    who.add_argument("--spare", action="store_true",
                     help="start without an id and become the worker whose id arrives on "
                          "stdin (one line: WID, or WID J=… C=…)")
    p.add_argument("--theta", metavar="J=…,C=…", default=None,
                   help="with --id: run this hypothesis θ = (J, C) under the id, one outside "
                        "the scenario's grid (a moving bank's newcomer), e.g. J=7680,C=150")
    p.add_argument("--join-tick", type=parse_join_tick, default=None, metavar="K",
                   help="with --id: the tick this worker joins at (a moving bank's newcomer: "
                        "the move's tick + 1); its tick clock starts there so that z(K) is "
                        "filtered at once")
    p.add_argument("--slot", type=int, default=None, metavar="INDEX",
                   help="a moving bank in the security profile: the slot this worker holds "
                        "(its keys and its certificate worker-s<INDEX>; a newcomer: the "
                        "retired worker's)")
    runtime.add_stats_argument(p)
    runtime.add_loop_arguments(p)


def config(args: argparse.Namespace) -> WorkerConfig:
    """ValueError for an id outside the scenario's bank without --theta, a malformed θ or
    one that does not name the model's parameters, a spare with --theta, or a spare with
    --secure."""
    loop = runtime.loop_ref(args)
    ids = loop.scenario.hypothesis_ids
    if args.spare and args.theta is not None:
        raise ValueError("--theta with --spare: a spare's θ comes with its id on stdin")
    if args.spare and args.join_tick is not None:
        raise ValueError("--join-tick with --spare: a spare's join tick comes with its id on "
                         "stdin")
    theta = None if args.theta is None else parse_theta(args.theta)
    if theta is not None:
        own_hypothesis(loop.scenario, args.wid, theta)  # θ names the model's parameters
    if not args.spare and theta is None and args.wid not in ids:
        raise ValueError(f"--id {args.wid!r}: not a hypothesis of {loop.scenario.name} "
                         f"(ids: {', '.join(ids)}); --theta J=…,C=… runs one outside its grid")
    return WorkerConfig(loop=loop, wid=None if args.spare else args.wid, theta=theta,
                        join_tick=args.join_tick, slot=args.slot, stats=args.stats)


def argv(cfg: WorkerConfig) -> list[str]:
    """``worker --id WID SCENARIO ...`` (``--spare`` for a spare): what :func:`config` reads
    back as ``cfg``."""
    runtime.check_no_option(cfg, "handoff_timeout", "a worker's command line")
    who = ["--spare"] if cfg.wid is None else ["--id", cfg.wid]
    if cfg.theta is not None:
        who += ["--theta", theta_text(cfg.theta)]
    if cfg.join_tick is not None:
        who += ["--join-tick", str(cfg.join_tick)]
    if cfg.slot is not None:
        who += ["--slot", str(cfg.slot)]
    if cfg.stats is not None:
        who += ["--stats", str(cfg.stats)]
    return ["worker", *who, *runtime.loop_argv(cfg.loop)]
