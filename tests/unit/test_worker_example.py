"""The outside worker of examples/worker_minimal.py (docs/worker.md, no ``pac`` import) runs
the run's filter and controller from ``model.npz`` alone, whatever the model: the paper's,
the DC motor (θ = J, b) and REMUS depth (n = 3, the reference state the third).

Reference: pac's own worker filter (``pac.workers.hypothesis.HypothesisFilter``), which fusion
checks every report against (docs/protocol.md §8.1), fed the engine's z and applied u of one
run; the product's workers equal the engine to about 1e-13, so the example is held to 1e-12
(as in tests/system/test_external_worker.py).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from messages import DC_MOTOR

from pac.core import scenario
from pac.deploy.run import RunConfig, write_model
from pac.engine.simulate import simulate
from pac.workers.hypothesis import HypothesisFilter
from pac.workers.service import own_sequences

EXAMPLE = Path(__file__).parents[2] / "examples" / "worker_minimal.py"
ATOL = 1e-12  # the module docstring


def example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("worker_minimal", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(("spec", "duration", "reference"),
                         [("sim1", 3.0, "heading"), (DC_MOTOR, 1.0, "angle"),
                          ("remus-depth", 3.0, "depth"), ("remus-depth-pitch", 3.0, "depth")],
                         ids=["paper", "dc-motor", "remus", "remus-two-outputs"])
def test_the_example_worker_reports_what_pacs_filter_does(tmp_path: Path, spec: str,
                                                          duration: float,
                                                          reference: str) -> None:
    sc = scenario.load(spec, duration=duration)
    path = write_model(RunConfig(scenario=sc, out=tmp_path), tmp_path / "model.npz")
    ref = simulate(sc, mc=1, seed=3, compare=False).arrays
    z, u = ref["z"][0], ref["u"][0]
    psi = sc.psi_cmd()
    worker = example()
    with np.load(path) as model:
        assert list(model["states"]) == list(sc.model.states)
        assert model["states"][int(model["reference_index"])] == reference
        assert list(model["parameters"]) == list(sc.model.parameters)
        filters = [worker.Filter(model, h.id) for h in sc.hypotheses]
    for h, outside in zip(sc.hypotheses, filters, strict=True):
        assert outside.theta == sc.model.theta(h.theta)
        own = HypothesisFilter(sc, h, own_sequences(sc, h))
        for k in range(sc.steps):
            u_applied = 0.0 if k == 0 else float(u[k - 1])
            zk = z[k].tolist()  # a number, or the p outputs (as the wire's z)
            want = own.step(k, zk, u_applied, float(psi[k]))
            got = outside.step(k, zk, u_applied, float(psi[k]))
            np.testing.assert_allclose([got["loglik"], got["u"], *got["x"]],
                                       [want.loglik, want.u, *want.x], rtol=0, atol=ATOL,
                                       err_msg=f"{h.id} k={k}")
            np.testing.assert_allclose(got["P"], want.P, rtol=0, atol=ATOL)
