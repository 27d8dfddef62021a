"""Large banks distributed, their workers several hypotheses to a process
(docs/architecture.md §7, "Several hypotheses per worker process"): a 32-bank in 4 worker
processes equals the in-process engine in lockstep with every hypothesis fused from tick 0,
and a process of 4 hypotheses SIGKILLed at 10 Hz costs no tick. The 64-worker bank, one
process each (an 8 × 8 grid equal to the in-process engine to 1e-9), runs on three hosts in
tests/system/test_netns.py.

What it guards: every hypothesis of a large bank is heard by both replicas from tick 0. The
loop's links are explicit and linear in the bank (docs/architecture.md §7, "Topology";
``bench/bench_topology.py``): each worker process dials the plant, the replicas and the hub,
and a hypothesis no replica hears anyway is listed in the plant's probes as unheard and its
process re-opens its session (docs/protocol.md §7, "An unheard worker").
``bench/bench_bank.py`` does 10 starts per size, ``bench/bench_realtime.py`` the 10 Hz runs.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pac.bus import free_tcp_port
from pac.deploy.run import Fault, RunConfig, process_names, run
from pac.engine.simulate import simulate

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


def lockstep(tmp_path: Path, n: int, ticks: int, tag: str, seed: int = 0,
             **kw: Any) -> RunConfig:
    return RunConfig(scenario=grid_scenario(n, ticks, tmp_path), out=tmp_path / f"run_{tag}",
                     speed=None, seed=seed, startup_timeout=STARTUP_S,
                     fusion_deadline=FUSION_DEADLINE_S, plant_deadline=2 * FUSION_DEADLINE_S,
                     endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", **kw)


def test_32_hypotheses_in_4_worker_processes_equal_the_engine(tmp_path: Path) -> None:
    """An 8 × 4 bank, 8 hypotheses to a worker process: every hypothesis is in every tick's
    alive set, no tick is missed, and the trajectory and posterior equal the in-process
    engine's for the same seed (the reference: fault-free lockstep equals it to 1e-9,
    docs/architecture.md §1). Each process sends its 8 reports of a tick as one batch
    (docs/protocol.md §6.3.1), each entry the bytes a process of one hypothesis publishes, so
    fusion checks them exactly as ever: each replica's log counts a batch per process and
    tick at least."""
    n = 32
    cfg = lockstep(tmp_path, n, 20, "0", hypotheses_per_worker=8)
    assert [p for p in process_names(cfg) if p.startswith("worker-")] == [
        "worker-j1c1..j8c1", "worker-j1c2..j8c2", "worker-j1c3..j8c3", "worker-j1c4..j8c4"]
    sim = run(cfg, timeout=TIMEOUT)
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    silent = [w for w, a in zip(cfg.scenario.hypothesis_ids, alive.T, strict=True)
              if not a.all()]
    assert not silent, f"not fused every tick: {silent}"
    assert sim.summary["loop"]["missed_ticks"] == 0
    ref = simulate(cfg.scenario, mc=1, seed=cfg.seed, compare=False).arrays
    for key in ("z", "u", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    for fid in cfg.fusion_ids:
        log = (cfg.out / "logs" / f"fusion-{fid}.log").read_text()
        batches = re.search(r"(\d+) batches", log)
        assert batches is not None and int(batches[1]) >= 4 * 20, log[-2000:]


@pytest.mark.serial
def test_sigkill_of_a_process_of_4_hypotheses_at_10_hz_misses_no_tick(tmp_path: Path) -> None:
    """An 8 × 2 bank in 4 worker processes, real time at 10 Hz with the default deadlines;
    SIGKILL the process of j1c1..j4c1 at 2 s: no tick is missed (fusion renormalizes over the
    other 12 from the tick its tokens go, docs/architecture.md §7; they stay in), each
    posterior sums to 1 with the 4 out of it while they are gone, the spare takes over the
    process's 4 hypotheses (its stdin line names them; one hand-off for the four) and each is
    back in the applied controls and stays there to the end. Judged from the tick in flight
    at the kill: before it, as in any run at 10 Hz on a loaded machine, a report may miss
    fusion's deadline of 50 ms (seen at tick 0, the processes' first reports)."""
    n, kill_s = 16, 2.0
    sc = grid_scenario(n, 50, tmp_path)  # 5 s at 10 Hz: 3 s for the spare's hand-off
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=1.0, hypotheses_per_worker=4,
                    faults=(Fault("worker-j1c1..j4c1", "kill", kill_s),),
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    sim = run(cfg, timeout=TIMEOUT)
    loop = sim.summary["loop"]
    assert loop["ticks"] == sc.steps and loop["missed_ticks"] == 0 and not sim["missed"].any()
    assert loop["restarts"]["worker-j1c1..j4c1"] >= 1
    alive = np.asarray(sim["alive"]).reshape(-1, n)
    ids = sc.hypothesis_ids
    killed = [ids.index(w) for w in ("j1c1", "j2c1", "j3c1", "j4c1")]
    others = [i for i in range(n) if i not in killed]
    k = int(np.searchsorted(sim["published_monotonic"], loop["faults"][0]["sent_monotonic"]))
    k -= 1  # the tick in flight
    out = [(int(t), ids[i]) for t, i in zip(*np.nonzero(~alive), strict=True)]
    assert alive[k:, others].all(), (k, out)
    gone = k + np.flatnonzero(~alive[k:, killed].all(axis=1))
    back = k  # none out: the spare reported in their names before fusion's deadline
    if gone.size:
        back = gone[-1] + 1
        assert back < sc.steps, "the killed process's hypotheses were not back by the end"
    assert alive[back:].all(), (k, out)
    spare_log = (cfg.out / "logs" / "spare-1.log").read_text()
    assert "j1c1+j2c1+j3c1+j4c1: hand-off from fusion" in spare_log, spare_log[-2000:]
    np.testing.assert_allclose(sim["posterior"][0].sum(axis=1), 1.0, atol=1e-9)
    assert (sim["posterior"][0][~sim["alive"]] == 0).all()
