"""A bank of 32 workers (a J × C grid) distributed in lockstep: every worker's reports reach
fusion from tick 0. The 64-worker bank (an 8 × 8 grid equal to the in-process engine to 1e-9)
runs on three hosts in tests/system/test_netns.py.

What it guards: every worker of a large bank is heard by both replicas from tick 0. The loop's
links are explicit and linear in the bank (docs/architecture.md §7, "Topology";
``bench/bench_topology.py``): each worker dials the plant, the replicas and the hub, and a
worker no replica hears anyway is listed in the plant's probes as unheard and re-opens its
session (docs/protocol.md §7, "An unheard worker"). ``bench/bench_bank.py`` does 10 starts per
size.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pac.bus import free_tcp_port
from pac.deploy.run import RunConfig, run

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bench_bank import grid_scenario

pytestmark = pytest.mark.slow

TIMEOUT = 900.0  # bound on one whole run on a shared 2-core machine [s]
#: The plant's readiness wait: a bound on a start of 35 processes on a shared 2-core machine
#: (measured 7-56 s), heals of unheard workers included.
STARTUP_S = 90.0
#: Lockstep deadlines, fusion's and the plant's. The default (0.1 s) excludes a live worker
#: whose report is late because 35 processes share two cores (one worker out of one tick in
#: three); a silent worker — what this test is about — is out however long fusion waits.
#: The same reason and values as tests/system/test_hostile.py's.
FUSION_DEADLINE_S = 1.0


def lockstep(tmp_path: Path, n: int, ticks: int, tag: str, seed: int = 0) -> RunConfig:
    return RunConfig(scenario=grid_scenario(n, ticks, tmp_path), out=tmp_path / f"run_{tag}",
                     lockstep=True, seed=seed, startup_timeout=STARTUP_S,
                     fusion_deadline=FUSION_DEADLINE_S, plant_deadline=2 * FUSION_DEADLINE_S,
                     endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")


def test_every_worker_of_32_is_fused_from_tick_0(tmp_path: Path) -> None:
    """A short start of a 32-worker bank: every worker is in every tick's alive set (before
    the crossed-links fix 3 of 4 starts had 2-10 silent workers, before the heal of unheard
    workers about one start in three had 1-2; ``bench/bench_bank.py`` does 10 starts)."""
    n = 32
    cfg = lockstep(tmp_path, n, 3, "0")
    sim = run(cfg, timeout=TIMEOUT)
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    silent = [w for w, a in zip(cfg.scenario.hypothesis_ids, alive.T, strict=True)
              if not a.all()]
    assert not silent, f"not fused every tick: {silent}"
    assert sim.summary["loop"]["missed_ticks"] == 0
