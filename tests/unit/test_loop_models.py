"""The distributed loop's services for a model other than the paper's, in lockstep on the
in-memory bus: the plant's vehicle (``pac.plant.vehicle``), one worker filter per hypothesis
(``pac.workers.hypothesis``) and a fusion replica (``pac.fusion.service``, its plausibility
and exact checks included), their messages encoded and decoded as on the wire.

Reference: the in-process engine (``pac.engine.simulate``) with the same seed, which the
lockstep loop reproduces to 1e-9 (docs/architecture.md §1): the DC motor of
examples/dc_motor (n = 2, its own file's factory), REMUS depth (n = 3, the depth measured
and commanded), the paper's heading under the nonlinear truth (the plant integrates the ODE
as the engine does) and two masses on a spring behind an actuator lag (n = 5, a factory
written here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import memory_fusion

from pac import wire
from pac.core import scenario
from pac.engine.simulate import simulate
from pac.plant.vehicle import Vehicle
from pac.workers.hypothesis import HypothesisFilter
from pac.workers.service import own_sequences

DC_MOTOR = str(Path(__file__).parents[2] / "examples" / "dc_motor" / "dc_motor.toml")
ENGINE_ATOL = 1e-9  # docs/architecture.md §1
RUN = "r1"
V = wire.DEFAULT_VEHICLE


def lockstep(sc: scenario.Scenario, seed: int) -> dict[str, np.ndarray]:
    """The arrays of §6 of one lockstep run of the services' cores."""
    veh = Vehicle(sc, seed)
    fusion, controls = memory_fusion(sc, run=RUN)
    filters = {h.id: HypothesisFilter(sc, h, own_sequences(sc, h)) for h in sc.hypotheses}
    z, u, x_hat, post = [], [], [], []
    for k in range(sc.steps):
        outputs, psi, u_prev = veh.measure(), veh.psi_cmd(k), veh.u_prev
        zk = outputs[0] if len(outputs) == 1 else outputs  # as the plant publishes z
        fusion.on_measurement(wire.Measurement(
            run=RUN, epoch=1, k=k, t=k * sc.dt, z=zk, u_applied=u_prev, psi_cmd=psi).encode(),
            float(k))
        for wid, f in filters.items():
            out = f.step(k, zk, u_prev, psi)
            fusion.on_report(wire.worker_report_key(V, wid), wire.WorkerReport(
                run=RUN, epoch=1, k=k, wid=wid, theta=f.theta, loglik=out.loglik, u=out.u,
                x=out.x, P=out.P).encode(), k + 0.01)
        c = fusion.poll(k + 0.02)
        assert c is not None and c.k == k and not c.fallback, k
        assert not c.implausible and c.rejected == 0, (k, c.implausible)
        veh.apply(c.u)
        z.append(zk)
        u.append(veh.u_prev)
        x_hat.append(c.x)
        post.append([c.posterior[w] for w in sc.hypothesis_ids])
    assert len(controls) == sc.steps
    return {"z": np.array([z]), "u": np.array([u]), "x_hat": np.array([x_hat]),
            "posterior": np.array([post])}


@pytest.mark.parametrize(("spec", "duration"), [(DC_MOTOR, 1.0), ("remus-depth", 6.0),
                                                ("heading-nonlinear", 6.0),
                                                ("remus-depth-pitch", 6.0)],
                         ids=["dc-motor", "remus-depth", "heading-nonlinear",
                              "remus-depth-pitch"])
def test_the_services_reproduce_the_engine_for_another_model(spec: str, duration: float
                                                             ) -> None:
    sc = scenario.load(spec, duration=duration)
    ref = simulate(sc, mc=1, seed=5, compare=False).arrays
    got = lockstep(sc, seed=5)
    assert got["x_hat"].shape == ref["x_hat"].shape == (1, sc.steps, sc.model.n)
    for key in ("z", "u", "x_hat", "posterior"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=ENGINE_ATOL, err_msg=key)


#: Two masses coupled by a spring, the first pushed through an actuator lag: n = 5, the first
#: mass's mass unknown.
TWO_MASSES = '''
import pac

def two_masses(theta, plant):
    m1, m2, k, c, T = theta["m1"], plant["m2"], plant["k"], plant["c"], plant["T"]
    return pac.LinearModel(
        A=[[0, 1, 0, 0, 0], [-k / m1, -c / m1, k / m1, 0, 1 / m1], [0, 0, 0, 1, 0],
           [k / m2, 0, -k / m2, -c / m2, 0], [0, 0, 0, 0, -1 / T]],
        B=[[0], [0], [0], [0], [plant["K"] / T]], G=[[0], [0], [0], [0], [1]],
        H=[[1, 0, 0, 0, 0]], states=("x1", "v1", "x2", "v2", "force"),
        units=("m", "m/s", "m", "m/s", "N"), reference="x1")
'''
TWO_MASSES_TOML = '''
dt = 0.05
duration = 3.0
[model]
factory = "two_masses.py:two_masses"
parameters = { m1 = "kg" }
[plant]
m2 = 1.0
k = 4.0
c = 0.5
T = 0.2
K = 2.0
[noise]
Q = 0.01
R = 0.001
[command]
amplitude = 1.0
switch_every = 1.5
[[truth]]
m1 = 2.0
[hypotheses]
m1 = [1.0, 2.0, 4.0]
'''


def test_the_services_reproduce_the_engine_for_a_five_state_model(tmp_path: Path) -> None:
    (tmp_path / "two_masses.py").write_text(TWO_MASSES)
    (tmp_path / "two_masses.toml").write_text(TWO_MASSES_TOML)
    sc = scenario.load(tmp_path / "two_masses.toml")
    assert sc.model.n == 5
    ref = simulate(sc, mc=1, seed=5, compare=False).arrays
    got = lockstep(sc, seed=5)
    for key in ("z", "u", "x_hat", "posterior"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=ENGINE_ATOL, err_msg=key)
    assert got["posterior"][0, -1, 1] > 0.9  # the true m1 identified: the loop is closed


def test_a_report_of_another_models_size_is_refused() -> None:
    """A 3-state report to a DC motor's fusion (n = 2) is refused at decoding (``range``,
    naming x) and takes no slot: the tick is fused from the other workers' reports."""
    sc = scenario.load(DC_MOTOR, duration=0.1)
    fusion, _ = memory_fusion(sc, run=RUN)
    fusion.on_measurement(wire.Measurement(run=RUN, epoch=1, k=0, t=0.0, z=0.0, u_applied=0.0,
                                           psi_cmd=0.0).encode(), 0.0)
    liar, *others = sc.hypotheses
    fusion.on_report(wire.worker_report_key(V, liar.id), wire.WorkerReport(
        run=RUN, epoch=1, k=0, wid=liar.id, theta={"J": 0.005, "b": 0.1}, loglik=-1.0, u=0.0,
        x=(0.0, 0.0, 0.0), P=tuple(tuple(r) for r in np.eye(3).tolist())).encode(), 0.01)
    for h in others:
        out = HypothesisFilter(sc, h, own_sequences(sc, h)).step(0, 0.0, 0.0, 0.0)
        fusion.on_report(wire.worker_report_key(V, h.id), wire.WorkerReport(
            run=RUN, epoch=1, k=0, wid=h.id, theta=sc.model.theta(h.theta), loglik=out.loglik,
            u=out.u, x=out.x, P=out.P).encode(), 0.02)
    c = fusion.poll(fusion.cfg.startup_wait + 0.01)  # the first tick awaits the whole bank
    assert c is not None and c.alive == tuple(h.id for h in others) and c.rejected == 1


def test_a_measurement_of_another_number_of_outputs_is_refused() -> None:
    """The services of remus-depth-pitch (p = 2) take a z of two numbers and refuse one number
    or three; the paper's (p = 1) refuse an array: each as ``range``, naming Measurement.z."""
    two = wire.Bounds.for_scenario(scenario.load("remus-depth-pitch"))
    one = wire.Bounds.for_scenario(scenario.load("sim1"))

    def payload(z: float | tuple[float, ...]) -> bytes:
        return wire.Measurement(run=RUN, epoch=1, k=0, t=0.0, z=z, u_applied=0.0,
                                psi_cmd=0.0).encode()

    assert wire.decode_measurement(payload((1.0, 0.1)), bounds=two).outputs == (1.0, 0.1)
    assert wire.decode_measurement(payload(1.0), bounds=one).outputs == (1.0,)
    for bounds, z, says in ((two, 1.0, "expected an array of 2 entries"),
                            (two, (1.0, 0.1, 0.0), "expected 2 entries"),
                            (one, (1.0, 0.1), "expected a number"),
                            (two, (1.0, 1e9), r"Measurement.z\[1\]: expected \|z\| <= 10000")):
        with pytest.raises(wire.WireError, match=says) as err:
            wire.decode_measurement(payload(z), bounds=bounds)
        assert err.value.field.startswith("Measurement.z")
        assert err.value.reason is wire.RejectReason.RANGE
