"""Run a hypothesis-filter worker: the Kalman filter and LQ controller of hypothesis WID.

It reports its log-likelihood, control, estimate and covariance each tick on
pac/<vehicle>/worker/<WID>/report and holds the liveliness token pac/<vehicle>/alive/worker/<WID>.
With --id repeated, one process hosts each hypothesis named, on its one zenoh session, each
with its own keys, token and reports (a large bank on few cores: docs/architecture.md §7).

With --spare instead of --id it starts as a spare: imports done, the offline sequences of
every hypothesis computed, its session open on the mesh, it waits for one line on stdin — a
hypothesis id — and becomes that worker at once (handing off from the fused state as a
restarted worker does). `pac run` and `pac launch` keep one spare per host and hand it the id
of a worker that died. Not with --secure (a worker is named by its certificate) but for a
moving bank, whose certificates name slots: that spare opens its session only once the line
names its slot (`m1 J=… C=… k=K s=3`).

examples:
  pac worker --id j1 sim2 --run r1 --connect tcp/127.0.0.1:7447
  pac worker --id j1 --id j2 sim2 --run r1 --connect tcp/127.0.0.1:7447
  echo j1 | pac worker --spare sim2 --run r1 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import os
import sys

from pac import runtime
from pac.deploy.supervisor import READY_FD_ENV
from pac.workers import command
from pac.workers.service import main, spare_main


def add_arguments(p: argparse.ArgumentParser) -> None:
    command.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level,
                          "worker-spare" if args.spare else f"worker-{'+'.join(args.wid)}")
    cfg = command.config(args)
    if cfg.wid is None:
        return spare_main(cfg, runtime.stop_on_signals(), read_wid, tell_ready)
    return main(cfg, runtime.stop_on_signals())


def tell_ready() -> None:
    """Write one byte to the supervisor's readiness pipe, if it gave one."""
    fd = os.environ.pop(READY_FD_ENV, None)
    if fd is not None:
        os.write(int(fd), b"1")
        os.close(int(fd))


def read_wid() -> str | None:
    """The first line on stdin, stripped; None at end of file or for an empty line."""
    line = sys.stdin.readline().strip()
    return line or None
