"""A worker that no replica hears is noticed and healed (docs/protocol.md §7, "An unheard
worker"): j2 of a lockstep sim1 loop is a real ``pac worker`` process whose publications go,
for a while, to a zenoh session linked to nobody (tests/unheard_worker.py) — from its start,
then again from its 101st report on.

Without the heal the first phase alone stops the loop: the plant's readiness round trip never
completes (no answer of j2 reaches it), and once it gives up j2 is in no control for good.
With it, j2 re-opens its session each time:

* at start-up, before tick 0, so the loop is fault-free: equal to the in-process engine
  (``pac.engine.simulate.simulate``, same seed; docs/architecture.md §1) to 1e-9 up to the
  second phase, every worker in every control;
* mid-run, j2 is back in the applied controls within 2 s to notice plus 2 s to heal of its
  first tick out (docs/protocol.md §7), for good; 0 missed ticks, no fallback, no restart.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
from procs import Procs  # tests/procs.py

from pac.bus import free_tcp_port
from pac.core import scenario
from pac.deploy.run import DistributedRun, RunConfig
from pac.engine.simulate import simulate
from pac.workers import command as worker_command
from pac.workers.service import WorkerConfig

pytestmark = pytest.mark.slow

HELPER = Path(__file__).resolve().parents[1] / "unheard_worker.py"
SEED = 5
HEARD_REPORTS = 100  # j2's second session is heard for ticks 0-99, then not
#: 200 s of sim1, 2000 ticks: about 5 s at the lockstep rate of docs/benchmarks.md (381
#: ticks/s), 40 s at load average 30, so the loop outlasts the mid-run heal (1.7-2.3 s).
DURATION_S = 200.0
NOTICE_S = HEAL_S = 2.0  # docs/protocol.md §7: noticed within 2 s, healed within 2 s
TIMEOUT = 600.0  # bound on the whole run [s]: at load average 150 the loop ran 8 ticks/s


@pytest.mark.serial
def test_an_unheard_worker_reopens_its_session_and_rejoins(tmp_path: Path) -> None:
    sc = scenario.load("sim1").with_duration(DURATION_S)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", seed=SEED, speed=None,
                    external=("j2",), endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    argv = worker_command.argv(WorkerConfig(cfg.loop(), "j2"))[1:]  # without "worker"
    procs = Procs(tmp_path)
    try:
        with DistributedRun(cfg) as dr:
            procs.start("j2", [sys.executable, str(HELPER), "--heard-reports",
                               str(HEARD_REPORTS), *argv])
            assert dr.wait(timeout=TIMEOUT) == 0
        assert procs.procs["j2"].wait(TIMEOUT) == 0  # it ends with the run, by itself
    finally:
        procs.stop_all()
    log = procs.stderr("j2")
    unheard = re.findall(r"worker j2 is unheard: (.*); re-opening", log)
    reopened = [float(s) for s in re.findall(r"session re-opened in ([0-9.]+) s", log)]
    print(f"\nj2 unheard: {unheard}; re-opened in {reopened} s")
    assert len(unheard) == len(reopened) == 2, log[-3000:]
    assert "probes have listed it" in unheard[0] and "fused" in unheard[1], unheard

    sim = dr.result()
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and loop["fallback_ticks"] == 0
    assert not any(loop["restarts"].values()), loop["restarts"]
    j2 = sc.hypothesis_ids.index("j2")
    alive = np.asarray(sim["alive"])
    out = np.flatnonzero(~alive[:, j2])
    assert out.size, "j2 never left: its second session was heard throughout"
    left = int(out[0])
    assert left >= HEARD_REPORTS and alive[:left].all()  # healed before tick 0
    ref = simulate(sc, mc=1, seed=SEED, compare=False).arrays
    for key in ("z", "u", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key][:, :left], ref[key][:, :left], rtol=0, atol=1e-9,
                                   err_msg=key)
    back = left + int(np.flatnonzero(alive[left:, j2])[0])
    t = np.asarray(sim["published_monotonic"])
    print(f"j2 out from tick {left} to {back - 1}: {t[back] - t[left]:.3f} s")
    assert t[back] - t[left] <= NOTICE_S + HEAL_S
    assert alive[back:].all(), np.flatnonzero(~alive[back:].all(axis=1))[:10] + back
