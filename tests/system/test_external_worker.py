"""A worker written from the docs alone (examples/worker_minimal.py: zenoh, msgpack, numpy,
no ``pac`` import) stands in for j2 of sim1 under ``pac run --external j2``, in lockstep:
the docs (docs/worker.md, docs/protocol.md) stay sufficient to write one.

Reference: the in-process engine (``pac.engine.simulate``) for the same seed, which fault-free
lockstep equals (docs/architecture.md §1); until the worker is killed the loop is fault-free,
and the product's workers equal the engine to about 1e-13 (docs/protocol.md §8.1), so the
outside worker is held to 1e-12.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from procs import Procs  # tests/procs.py

import pac
from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port
from pac.core import scenario
from pac.engine.simulate import simulate

pytestmark = pytest.mark.slow

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "worker_minimal.py"
SEED = 4
KILL_AT = 120  # tick at which the test kills the outside worker
WAIT_S = 120.0  # bound on each wait of the test [s]


@pytest.mark.serial
def test_an_outside_worker_equals_the_engine_and_rejoins_after_sigkill(tmp_path: Path) -> None:
    """Fault-free until the kill: equal to the engine to 1e-12, every worker alive, 0 missed;
    after a SIGKILL of the outside worker and a restart it hands off, rejoins the posterior
    and is in every applied control from then on (a replica its reports reach late waits
    for them or holds its control back: docs/protocol.md §8.1); no replica counts an
    implausible report; the worker exits on its own when the
    plant's token goes, and so do the run's own workers and replicas."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "run"
    procs = Procs(tmp_path)
    pac_run = [sys.executable, "-m", "pac.cli", "run", "sim1", "--lockstep", "--seed", str(SEED),
               "--external", "j2", "--endpoint", endpoint, "--out", str(out)]
    worker = [sys.executable, str(EXAMPLE), "--id", "j2", "--endpoint", endpoint]
    reached = threading.Event()

    def on_progress(_key: str, payload: bytes) -> None:  # zenoh's thread: only set the event
        m = wire.try_decode(wire.decode_measurement, payload, None)
        if m is not None and m.k >= KILL_AT:
            reached.set()

    try:
        procs.start("run", pac_run)
        # the run prints its instructions once its hub is up, which a client needs at open
        procs.wait_for("run", r"run id \w+, endpoint", WAIT_S, "out")
        with ZenohBus(client_config(endpoint)) as bus:
            bus.subscribe(wire.progress_key(), on_progress)
            first = procs.start("worker-1", worker)
            assert reached.wait(WAIT_S), procs.stderr("run")[-2000:]
            first.send_signal(signal.SIGKILL)
            first.wait(WAIT_S)
            procs.start("worker-2", worker)
            procs.wait_for("worker-2", r"hand-off from fusion \w+ at tick \d+", WAIT_S, "out")
            assert procs.procs["run"].wait(WAIT_S) == 0, procs.stderr("run")[-2000:]
        # the plant's token went with the run: the worker ends within its lease (2 s)
        assert procs.procs["worker-2"].wait(WAIT_S) == 0
        assert "the plant's token is gone after tick 599" in procs.text("worker-2", "out")
    finally:
        procs.stop_all()
    assert "run id " in procs.text("run", "out") and "pac/auv0/worker/j2/report" in \
        procs.text("run", "out")

    sim = pac.load(out)
    sc = scenario.load("sim1")
    ref = simulate(sc, mc=1, seed=SEED, compare=False).arrays
    j2 = sc.hypothesis_ids.index("j2")
    alive = sim["alive"][:, j2]
    left = int(np.flatnonzero(~alive)[0])  # the first tick without it: the kill
    assert left >= KILL_AT - 1
    assert sim["alive"][:left].all()
    for key in ("z", "u", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key][:, :left], ref[key][:, :left], rtol=0, atol=1e-12,
                                   err_msg=key)
    back = left + int(np.flatnonzero(alive[left:])[0])  # it rejoined...
    assert alive[back:].all(), np.flatnonzero(~alive[back:]) + back  # ...for good
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and loop["fallback_ticks"] == 0
    for fid in ("a", "b"):
        assert "implausible {}" in (out / "logs" / f"fusion-{fid}.log").read_text()
    # the run's own workers and replicas ended with the plant, not by pac run's SIGTERM
    for name in ("worker-j1", "worker-j3", "worker-j4", "fusion-a", "fusion-b"):
        assert "the plant ended the run" in (out / "logs" / f"{name}.log").read_text(), name
