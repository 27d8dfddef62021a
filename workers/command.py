"""A worker's command line: :func:`argv` of a :class:`WorkerConfig` (``--id WID``, with
``--theta J=…,C=…`` for a hypothesis outside the scenario's grid; ``--id`` once per hypothesis
for a process that hosts several; or ``--spare``), and :func:`add_arguments` and
:func:`config` reading it back: the ids here, every other option derived from the config's
fields (:func:`pac.runtime.option`). ``pac run`` and launch manifests
build workers' commands here, ``pac worker`` parses them; :func:`groups` and
:func:`default_per_process` say how they split a bank into worker processes
(docs/architecture.md §7, "Several hypotheses per worker process")."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from typing import Final

from pac import runtime
from pac.workers.service import WorkerConfig, own_hypothesis


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", dest="wid", metavar="WID", action="append",
                     help=runtime.option_of(WorkerConfig, "wid").help)
    who.add_argument("--spare", action="store_true",
                     help="start without an id and become the worker whose id arrives on "
                          "stdin (one line: WID, or WID J=… C=…)")
    runtime.add_role_arguments(p, WorkerConfig)


def config(args: argparse.Namespace) -> WorkerConfig:
    """ValueError for an id outside the scenario's bank without --theta, a malformed θ or
    one that does not name the model's parameters, a spare with --theta, a spare with
    --secure, or several ids with --theta, --join-tick, --slot or --secure."""
    loop = runtime.loop_ref(args)
    wids: list[str] = args.wid or []
    wid = wids[0] if wids else None
    ids = loop.scenario.hypothesis_ids
    if args.spare and args.theta is not None:
        raise ValueError("--theta with --spare: a spare's θ comes with its id on stdin")
    if args.spare and args.join_tick is not None:
        raise ValueError("--join-tick with --spare: a spare's join tick comes with its id on "
                         "stdin")
    fields = runtime.read_options(args, WorkerConfig)
    theta = fields["theta"]
    if theta is not None and wid is not None:
        own_hypothesis(loop.scenario, wid, theta)  # θ names the model's parameters
    for w in wids if theta is None else wids[1:]:
        if w not in ids:
            raise ValueError(f"--id {w!r}: not a hypothesis of {loop.scenario.name} "
                             f"(ids: {', '.join(ids)}); --theta J=…,C=… runs one outside its "
                             f"grid")
    return WorkerConfig(loop=loop, wid=None if args.spare else wid, more=tuple(wids[1:]),
                        **fields)


def argv(cfg: WorkerConfig) -> list[str]:
    """``worker --id WID [--id WID ...] SCENARIO ...`` (``--spare`` for a spare): what
    :func:`config` reads back as ``cfg``."""
    who = ["--spare"] if cfg.wid is None else [a for w in cfg.wids for a in ("--id", w)]
    return runtime.role_argv("worker", cfg, who)


#: Worker processes per core a bank gets by default (docs/architecture.md §7, "Several
#: hypotheses per worker process"; docs/benchmarks.md, "Two worker processes a core"): a
#: process costs about 1.5 ms of CPU a tick however few it hosts, a hypothesis about 0.1 ms
#: more, so fewer processes cost less and shorten the tick; two a core keep what a fault
#: takes of a large bank at a quarter on two cores. A bank of at most this many per core runs
#: one process per hypothesis; a larger one is grouped to about that many processes (on two
#: cores at 10 Hz: 64 hypotheses in 4 processes of 16 cost 29 ms of CPU a tick in all, p99
#: 17 ms, in 8 of 8 38 ms, p99 21 ms).
PROCESSES_PER_CORE = 2


def default_per_process(hypotheses: int, cores: int) -> int:
    """Hypotheses per worker process when none is given: as many as keep the process count
    at most about :data:`PROCESSES_PER_CORE` × ``cores`` (1 for a bank that fits)."""
    return max(1, math.ceil(hypotheses / (PROCESSES_PER_CORE * max(1, cores))))


def per_process(given: int | None, hypotheses: int, *, secure: bool, moving: bool) -> int:
    """Hypotheses per worker process of a bank of ``hypotheses`` (``pac run``, a manifest's
    host): ``given``, else 1 in the security profile (a worker's identity is its certificate,
    which names one hypothesis) or with a moving bank (a move retires one hypothesis's
    process), else :func:`default_per_process` on this machine's cores."""
    if given is not None:
        return given
    return 1 if secure or moving else default_per_process(hypotheses, cores())


#: Spare workers a host keeps ready when none is given (``pac run --spares``, a manifest
#: host's ``spares``), where spares can be (:func:`spares_allowed`).
DEFAULT_SPARES: Final = 1


def spares_allowed(secure: bool, moving: bool) -> bool:
    """Whether a spare can take a dead worker's id: not in the security profile, where a
    worker's certificate names its hypothesis and a spare's session is open before it knows
    which, but for a moving bank, whose certificates name slots and whose spare opens its
    session once told its slot (docs/security.md §12)."""
    return not secure or moving


def cores() -> int:
    """The cores this process may run on (its CPU affinity)."""
    return len(os.sched_getaffinity(0))


def groups(wids: Sequence[str], per_process: int) -> list[tuple[str, ...]]:
    """``wids`` in order, ``per_process`` to a worker process (the last may have fewer)."""
    if isinstance(per_process, bool) or not isinstance(per_process, int) or per_process < 1:
        raise ValueError(f"hypotheses per worker process = {per_process!r}: expected an int "
                         f">= 1")
    return [tuple(wids[i:i + per_process]) for i in range(0, len(wids), per_process)]

