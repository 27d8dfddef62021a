"""One run directory for any loop: a loop started by hand (``pac plant --out DIR``, the
workers and replicas each its own ``pac`` process, no ``pac run``) writes the runs.npz and
summary.json of docs/outputs.md, and ``pac figures`` and ``pac export`` read them.

Reference: the in-process engine for the same seed, which fault-free lockstep equals to 1e-9
(docs/architecture.md §1), and docs/summary.schema.json.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import assert_valid_summary
from procs import Procs  # tests/procs.py

import pac
from pac.bus import ZenohBus, free_tcp_port, peer_config
from pac.cli.main import main as pac_main
from pac.core import scenario
from pac.deploy.run import RunConfig, process_specs
from pac.engine.simulate import simulate

pytestmark = pytest.mark.slow

WAIT_S = 120.0  # bound on the run [s]


def test_a_hand_started_loop_writes_the_run_directory(tmp_path: Path) -> None:
    sc = scenario.load("sim1").with_duration(5.0)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "by-hand"
    cfg = RunConfig(scenario=sc, out=out, seed=2, endpoint=endpoint, speed=None, spares=0)
    procs = Procs(tmp_path)
    try:
        with ZenohBus(peer_config(endpoint, listen=True)):  # the mesh's hub
            for spec in process_specs(cfg, tmp_path / "record.msgpack"):
                argv = [*spec.argv, *(["--out", str(out)] if spec.name == "plant" else [])]
                procs.start(spec.name, argv)
            assert procs.procs["plant"].wait(WAIT_S) == 0, procs.stderr("plant")[-2000:]
    finally:
        procs.stop_all()
    sim = pac.load(out)
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False).arrays
    for key in ("z", "u", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    assert sim.summary["engine"] == "distributed" and sim.summary["loop"]["ticks"] == sc.steps
    assert sim.summary["loop"]["run_id"] == cfg.run_id
    assert_valid_summary(sim.summary)
    assert pac_main(["figures", str(out), "--out", str(tmp_path / "png")]) == 0
    assert list((tmp_path / "png").glob("*.png"))
    assert pac_main(["export", str(out), "--format", "csv", "--out", str(tmp_path / "csv")]) == 0
    assert (tmp_path / "csv" / "ticks.csv").is_file()
