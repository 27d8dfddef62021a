"""A model family as data (docs/models.md): the dc_motor example from a temporary folder, an
independent reference for a user model, the paper's scenarios bit-identical to the 3-state
engine they come from, and the errors of bad factories and scenarios.

References: the hand-written Kalman filter, Riccati recursion and Bayes update below, with
scipy.linalg.expm for the zero-order hold, and python-control's StateSpace (the ``control``
extra, in the test environment) for from_statespace; the
digests of sim1–sim4 were printed by the engine before it took models as data (the command is
in :data:`PAPER_DIGESTS`' comment).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from conftest import assert_valid_summary

import pac
from pac.cli.main import main
from pac.core import scenario
from pac.core.linear_model import LinearModel, ModelError
from pac.engine.simulate import simulate

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "dc_motor"

#: sha256 (first 16 hex digits) of the arrays of ``pac.simulate(name, mc=4, seed=0)`` (as
#: float64 bytes) and its mean adaptive cost, printed by the 3-state engine of commit 3f546a3
#: (before the model became data) for each name: ``hashlib.sha256(np.ascontiguousarray(
#: sim[key], dtype=np.float64).tobytes()).hexdigest()[:16]``.
PAPER_DIGESTS: dict[str, dict[str, Any]] = {
    "sim1": {
        "z": "fa0916446e694bda",
        "u": "41a496092ba172f8",
        "u_desired": "1ed3b0a4e63e6fe8",
        "x_true": "e06d1d827c521766",
        "x_hat": "be108ecf238ffc7d",
        "posterior": "b1b0d5c497e34435",
        "gains": "862157f5baf4a469",
        "cost_adaptive_mean": 42014.137865630015,
    },
    "sim2": {
        "z": "20835d083538cc00",
        "u": "fcb3b153d36040f4",
        "u_desired": "00fb8b3e74a05af9",
        "x_true": "fc40e3c08c455c20",
        "x_hat": "249813b0f5f4a09e",
        "posterior": "0925582df30dc332",
        "gains": "374084c49dffc249",
        "cost_adaptive_mean": 78640.67834691674,
    },
    "sim3": {
        "z": "d1f2f5c0e0c18d7e",
        "u": "344f570e10693b61",
        "u_desired": "b7e751fe00b74259",
        "x_true": "915261aca11b2a67",
        "x_hat": "9daf5f72050ea8ce",
        "posterior": "249baee8490c1e50",
        "gains": "374084c49dffc249",
        "cost_adaptive_mean": 88526.96140917265,
    },
    "sim4": {
        "z": "ba8ddb19073de936",
        "u": "c89369f33bcabab5",
        "u_desired": "9617d45664dfb274",
        "x_true": "2425de4078149b6f",
        "x_hat": "4d30f2342c341518",
        "posterior": "ead4b29277907206",
        "gains": "862157f5baf4a469",
        "cost_adaptive_mean": 52684.95303539639,
    },
}


@pytest.mark.parametrize("name", ["sim1", "sim2", "sim3", "sim4"])
def test_the_papers_scenarios_are_bit_identical_to_the_3_state_engine(name: str):
    """sim1–sim4 through the auv-heading factory give the very bits of the engine that had
    the paper's model written in (:data:`PAPER_DIGESTS`)."""
    expected = PAPER_DIGESTS[name]
    sim = simulate(name, mc=4, seed=0)
    assert scenario.load(name).model.factory == "auv-heading"
    for key, digest in expected.items():
        if key == "cost_adaptive_mean":
            assert sim.summary["cost"]["adaptive"]["mean"] == digest
            continue
        a = np.ascontiguousarray(sim[key], dtype=np.float64)
        assert hashlib.sha256(a.tobytes()).hexdigest()[:16] == digest, key


# ---------------------------------------------------------------- the example


def _example_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "motor"
    folder.mkdir()
    for f in ("dc_motor.py", "dc_motor.toml"):
        shutil.copy(EXAMPLE / f, folder / f)
    return folder


def test_the_dc_motor_example_runs_from_a_temporary_folder(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch):
    """``pac simulate dc_motor.toml`` from elsewhere finds the factory next to the file, and
    ``pac.simulate`` of the same file gives the same arrays."""
    folder = _example_folder(tmp_path)
    monkeypatch.chdir(tmp_path)  # neither the repository nor the example's folder
    out = tmp_path / "out"
    code = main(["simulate", str(folder / "dc_motor.toml"), "--mc", "3", "--duration", "2",
                 "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert_valid_summary(summary)
    with np.load(out / "runs.npz") as data:
        arrays = {k: data[k] for k in data.files}
    assert summary["model"]["states"] == ["angle", "rate"]
    assert summary["model"]["parameters"] == {"J": "kg m^2", "b": "N m s"}
    assert [h["theta"] for h in summary["hypotheses"]] == [
        {"J": j, "b": 0.1} for j in (0.005, 0.01, 0.02, 0.04)]
    (seg,) = summary["segments"]
    assert seg["true_id"] == "h2" and seg["time_to_p90_s"] is not None
    assert arrays["x_true"].shape == (3, 200, 2)
    assert arrays["theta"].shape == (4, 2)

    sim = pac.simulate(folder / "dc_motor.toml", mc=3, duration=2.0)
    for key in ("z", "u", "x_true", "x_hat", "posterior"):
        np.testing.assert_array_equal(sim[key], arrays[key])


# ---------------------------------------------------------------- the reference


def _reference(sc: scenario.Scenario, z: np.ndarray, u: np.ndarray,
               models: list[LinearModel]) -> tuple[np.ndarray, np.ndarray]:
    """Posterior (S, H) and fused control (S,) of one run, from its measurements z (S,) (or
    (S, p) for p outputs) and applied controls u (S,): per hypothesis filterpy's
    ``KalmanFilter`` (its predict and Joseph-form update) on scipy's zero-order hold, the
    finite-horizon LQ gain by the backward Riccati recursion in matrix form, the Gaussian
    likelihood N(ν; 0, S) of eq. (7) written out from the filter's innovation and its
    covariance, the Bayes update of eq. (6) with the floor, the fused control of eq. (5)."""
    from filterpy.kalman import KalmanFilter

    S, dt, n = sc.steps, sc.dt, models[0].n
    Qd = sc.Q * models[0].G @ models[0].G.T
    Hm = models[0].H
    p_out = Hm.shape[0]
    R = sc.R * np.eye(p_out) if sc.R_matrix is None else np.array(sc.R_matrix)
    ref = np.zeros((S, n))
    ref[:, models[0].reference_index] = sc.psi_cmd()
    Wx = np.array(sc.state_weight) if isinstance(sc.state_weight, tuple) else (
        sc.state_weight * np.eye(n))
    Wf = np.array(sc.terminal_weight) if isinstance(sc.terminal_weight, tuple) else (
        sc.terminal_weight * np.eye(n))
    filters = []
    for m in models:
        E = scipy.linalg.expm(np.block([[m.A, m.B], [np.zeros((1, n + 1))]]) * dt)
        Phi, Gam = E[:n, :n], E[:n, n:]
        X, gains = Wf, [None] * S
        for k in range(S - 1, -1, -1):
            Lk = np.linalg.solve(sc.control_weight + Gam.T @ X @ Gam, Gam.T @ X @ Phi)
            gains[k] = Lk
            X = Wx + Phi.T @ X @ (Phi - Gam @ Lk)
        kf = KalmanFilter(dim_x=n, dim_z=p_out, dim_u=1)
        kf.F, kf.B, kf.H, kf.Q, kf.R = Phi, Gam, Hm, Qd, R
        kf.x = np.array(sc.x0_hat, dtype=float)[:, None]
        kf.P = np.array(sc.P0, dtype=float)
        filters.append((kf, gains))
    H = len(models)
    p = np.full(H, 1.0 / H)
    post, fused = np.empty((S, H)), np.empty(S)
    for k in range(S):
        lik, u_i = np.empty(H), np.empty(H)
        for i, (kf, gains) in enumerate(filters):
            if k > 0:
                kf.predict(u=np.array([[u[k - 1]]]))
            kf.update(np.reshape(z[k], (p_out, 1)))
            nu, Sk = kf.y, kf.S
            lik[i] = (np.exp(-0.5 * (nu.T @ np.linalg.inv(Sk) @ nu).item())
                      / np.sqrt(np.linalg.det(2 * np.pi * Sk)))
            u_i[i] = -(gains[k] @ (kf.x[:, 0] - ref[k])).item()
        a = p * lik
        a = np.maximum(a / a.sum(), sc.floor)
        p = a / a.sum()
        post[k], fused[k] = p, p @ u_i
    return post, fused


def test_an_independent_reference_reproduces_posterior_and_fused_control(tmp_path: Path):
    """The engine's posterior and fused control of the dc_motor example equal a hand-written
    bank (:func:`_reference`) to 1e-9, run by run."""
    sc = scenario.load(_example_folder(tmp_path) / "dc_motor.toml", duration=1.0)
    sim = simulate(sc, mc=2, seed=3, compare=False)
    from pac.core import family

    models = [family.model_of(sc, h.theta) for h in sc.hypotheses]
    for run in range(2):
        post, fused = _reference(sc, sim["z"][run], sim["u"][run], models)
        np.testing.assert_allclose(sim["posterior"][run], post, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sim["u"][run], fused, rtol=1e-9, atol=1e-9)


def test_an_independent_reference_reproduces_a_model_of_two_outputs():
    """remus-depth-pitch measures depth and pitch (p = 2, R a 2 × 2 matrix): the engine's
    posterior and fused control equal the hand-written bank (:func:`_reference`, in matrix
    form) to 1e-9, run by run, and its z holds both outputs."""
    sc = scenario.load("remus-depth-pitch", duration=10.0)
    assert sc.model.p == 2 and sc.model.outputs == ("depth", "pitch")
    sim = simulate(sc, mc=2, seed=3, compare=False)
    assert sim["z"].shape == (2, sc.steps, 2)
    from pac.core import family

    models = [family.model_of(sc, h.theta) for h in sc.hypotheses]
    for run in range(2):
        post, fused = _reference(sc, sim["z"][run], sim["u"][run], models)
        np.testing.assert_allclose(sim["posterior"][run], post, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sim["u"][run], fused, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- LinearModel


def test_from_statespace_takes_the_documented_attributes():
    """``from_statespace`` reads A, B, C, D and dt (python-control's StateSpace attributes)."""
    class Sys:
        def __init__(self, dt: float) -> None:
            self.A, self.B = [[0.0, 1.0], [0.0, -10.0]], [[0.0], [5.0]]
            self.C, self.D, self.dt = [[1.0, 0.0]], [[0.0]], dt

    m = LinearModel.from_statespace(Sys(0), G=[[0.0], [1.0]], states=("angle", "rate"))
    np.testing.assert_array_equal(m.H, [[1.0, 0.0]])
    assert m.reference == "angle" and m.n == 2
    with pytest.raises(ModelError, match=r"sys.dt = 0.1: give a continuous-time system"):
        LinearModel.from_statespace(Sys(0.1))


@pytest.mark.slow  # `import control`: 1.8 s of CPU; in `make test`
def test_from_statespace_of_a_python_control_system():
    import control

    sys = control.ss([[0.0, 1.0], [0.0, -10.0]], [[0.0], [5.0]], [[1.0, 0.0]], [[0.0]])
    m = LinearModel.from_statespace(sys, G=[[0.0], [1.0]], states=("angle", "rate"))
    np.testing.assert_array_equal(m.A, [[0.0, 1.0], [0.0, -10.0]])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"A": [[0.0, 1.0]]}, r"LinearModel.A has shape \(1, 2\): must be square"),
    ({"B": [[1.0, 0.0]]}, r"LinearModel.B has shape \(1, 2\): must be \(2, 1\)"),
    ({"H": [[1.0, 0.0, 0.0]]}, r"LinearModel.H has shape \(1, 3\): must be \(p, 2\)"),
    ({"H": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]},
     r"LinearModel.H has shape \(2, 3\): must be \(p, 2\)"),
    ({"states": ("a",)}, r"LinearModel.states = \('a',\): must name the 2 states"),
    ({"reference": "speed"}, r"LinearModel.reference = 'speed': not one of"),
    ({"A": [[0.0, float("nan")], [0.0, 0.0]]}, r"LinearModel.A = .*must be finite"),
])
def test_a_malformed_model_names_its_field(kwargs: dict[str, Any], message: str):
    base: dict[str, Any] = {"A": [[0.0, 1.0], [0.0, -1.0]], "B": [[0.0], [1.0]],
                            "G": [[0.0], [1.0]], "H": [[1.0, 0.0]], "states": ("x", "v")}
    with pytest.raises(ModelError, match=message):
        LinearModel(**{**base, **kwargs})


# ---------------------------------------------------------------- bad factories, scenarios

FACTORY = '''
import pac

def motor(theta, plant):
    J, b = theta["J"], theta["b"]
    return pac.LinearModel(A=[[0.0, 1.0], [0.0, -b / J]], B=[[0.0], [plant["K"] / J]],
                           G=[[0.0], [1.0]], H=[[1.0, 0.0]], states=("angle", "rate"))

def raises(theta, plant):
    raise RuntimeError("no such motor")

def not_a_model(theta, plant):
    return [[0.0]]

def wrong_shape(theta, plant):
    return pac.LinearModel(A=[[0.0, 1.0], [0.0, -1.0]], B=[[0.0], [1.0], [2.0]],
                           G=[[0.0], [1.0]], H=[[1.0, 0.0]], states=("angle", "rate"))

def unobservable(theta, plant):  # the rate alone is measured: the angle is never seen
    return pac.LinearModel(A=[[0.0, 1.0], [0.0, -1.0]], B=[[0.0], [1.0]],
                           G=[[0.0], [1.0]], H=[[0.0, 1.0]], states=("angle", "rate"))

def uncontrollable(theta, plant):  # u moves nothing
    return pac.LinearModel(A=[[0.0, 1.0], [0.0, -1.0]], B=[[0.0], [0.0]],
                           G=[[0.0], [1.0]], H=[[1.0, 0.0]], states=("angle", "rate"))

def other_H(theta, plant):
    H = [[1.0, 0.0]] if theta["J"] < 0.015 else [[2.0, 0.0]]
    return pac.LinearModel(A=[[0.0, 1.0], [0.0, -1.0]], B=[[0.0], [1.0]],
                           G=[[0.0], [1.0]], H=H, states=("angle", "rate"))
'''


def _scenario(tmp_path: Path, factory: str = "models.py:motor", truth: str = "J = 0.01\nb = 0.1",
              extra: str = "") -> Path:
    (tmp_path / "models.py").write_text(FACTORY)
    path = tmp_path / "s.toml"
    path.write_text(textwrap.dedent(f"""\
        duration = 1.0
        {extra}
        [model]
        factory = "{factory}"
        parameters = {{ J = "kg m^2", b = "N m s" }}

        [plant]
        K = 0.05

        [[truth]]
        {truth}

        [hypotheses]
        J = [0.01, 0.02]
        b = [0.1]
        """))
    return path


@pytest.mark.parametrize(("factory", "truth", "message"), [
    ("missing.py:motor", "J = 0.01\nb = 0.1",
     r"'model.factory' = 'missing.py:motor': no file '.*missing.py'"),
    ("models.py:nothing", "J = 0.01\nb = 0.1",
     r"'model.factory' = 'models.py:nothing': 'models.py' has no function 'nothing'"),
    ("no_such_package.mod:f", "J = 0.01\nb = 0.1",
     r"cannot import 'no_such_package.mod'"),
    ("motor", "J = 0.01\nb = 0.1", r"'model.factory' = 'motor': must be a built-in"),
    ("models.py:raises", "J = 0.01\nb = 0.1",
     r"hypothesis 'h1' \{'J': 0.01, 'b': 0.1\}: model.factory 'models.py:raises' raised "
     r"RuntimeError: no such motor"),
    ("models.py:not_a_model", "J = 0.01\nb = 0.1", r"returned list, not a pac.LinearModel"),
    ("models.py:wrong_shape", "J = 0.01\nb = 0.1",
     r"LinearModel.B has shape \(3, 1\): must be \(2, 1\)"),
    ("models.py:motor", "J = 0.01", r"missing field 'truth\[0\].b'"),
    ("models.py:motor", "J = 0.01\nb = 0.1\nc = 1.0",
     r"unknown key 'truth\[0\].c' \(allowed: J, b, t_start\)"),
    ("models.py:motor", "t_start = 0.5\nJ = 0.01\nb = 0.1",
     r"'truth\[0\].t_start' = 0.5: must be 0"),
    ("models.py:unobservable", "J = 0.01\nb = 0.1",
     r"hypothesis 'h1' \{'J': 0.01, 'b': 0.1\}: not observable from y = Hx"),
    ("models.py:uncontrollable", "J = 0.01\nb = 0.1",
     r"hypothesis 'h1' \{'J': 0.01, 'b': 0.1\}: not controllable from u"),
    ("models.py:other_H", "J = 0.01\nb = 0.1",
     r"hypothesis 'h2' .* returned H = \[\[2.0, 0.0\]\].*must not depend on the parameters"),
])
def test_a_bad_factory_or_truth_names_the_field_and_value(tmp_path: Path, factory: str,
                                                          truth: str, message: str):
    path = _scenario(tmp_path, factory, truth)
    with pytest.raises(scenario.ScenarioError, match=message):
        scenario.load(path)


REMUS_TWO = Path(scenario.__file__).parent / "scenarios" / "remus-depth-pitch.toml"


@pytest.mark.parametrize(("old", "new", "message"), [
    ("R = [[0.01, 0.0], [0.0, 7.6e-5]]", "R = [[0.01, 0.0, 0.0], [0.0, 7.6e-5, 0.0]]",
     r"'noise.R' = .*: must be a 2x2 matrix"),
    ("R = [[0.01, 0.0], [0.0, 7.6e-5]]", "R = [[0.01, 0.0], [0.0, 0.0]]",
     r"'noise.R' = \[\[0.01, 0.0\], \[0.0, 0.0\]\]: eigenvalues must be >= 1e-09"),
    ("R = [[0.01, 0.0], [0.0, 7.6e-5]]", "R = [[0.01, 0.005], [0.0, 7.6e-5]]",
     r"'noise.R' = .*: must be symmetric positive semi-definite"),
    ('measure = "depth,pitch"', 'measure = "depth,speed"',
     r"plant.measure = 'depth,speed': must name distinct states"),
])
def test_bad_outputs_name_the_field(tmp_path: Path, old: str, new: str, message: str):
    """A model of two outputs: R of another size, not positive definite or not symmetric, a
    measured state the model lacks — each error names its field and value."""
    text = REMUS_TWO.read_text()
    assert old in text
    path = tmp_path / "two.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(scenario.ScenarioError, match=message):
        scenario.load(path)


def test_a_scalar_R_of_two_outputs_is_their_common_variance(tmp_path: Path):
    """``noise.R`` a number with p = 2 is R·I (docs/models.md)."""
    from pac.core import bank

    path = tmp_path / "two.toml"
    path.write_text(REMUS_TWO.read_text().replace("R = [[0.01, 0.0], [0.0, 7.6e-5]]",
                                                  "R = 0.01", 1))
    np.testing.assert_array_equal(bank.measurement_covariance(scenario.load(path)),
                                  0.01 * np.eye(2))


def test_a_factory_by_package_path_and_a_bad_state_count(tmp_path: Path):
    """``package.module:function`` imports the factory; x0_hat must have the model's n."""
    sc = scenario.load(_remus(tmp_path))
    assert sc.model.states == ("pitch_rate", "pitch", "depth")
    bad = _remus(tmp_path, "[initial]\nx0_hat = [0.0, 0.0]\n")
    with pytest.raises(scenario.ScenarioError,
                       match=r"'initial.x0_hat' = \[0.0, 0.0\]: must have 3 entries"):
        scenario.load(bad)


def _remus(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "remus.toml"
    path.write_text(textwrap.dedent("""\
        duration = 1.0
        [model]
        factory = "pac.core.vehicles:remus_pitch"
        parameters = { Iyy = "kg m^2", zg = "m" }

        [[truth]]
        Iyy = 3.45
        zg = 0.0196

        [hypotheses]
        Iyy = [3.45, 6.9]
        zg = [0.0196]
        """) + extra)
    return path


def test_another_models_moving_bank_steps_each_parameter(tmp_path: Path):
    """[bank] of another model (docs/models.md, "A bank that moves"): a step and limits per
    parameter, by default 1.5 and the nominal θ / 10 and · 10 (or the bank's extremes)."""
    path = _remus(tmp_path, "[bank]\nmoving = true\nstep = { Iyy = 2.0 }\n"
                            "max = { zg = 1.0 }\n")
    rule = scenario.load(path).bank
    assert rule.moving and rule.steps == (2.0, 1.5)
    # the nominal θ: the middle of each list, Iyy = 3.45 (of 3.45, 6.9) and zg = 0.0196
    assert rule.lower == (3.45 / 10, 0.0196 / 10) and rule.upper == (3.45 * 10, 1.0)


def test_each_model_names_its_controls_unit(tmp_path: Path):
    """``control_unit`` (docs/models.md): the paper's and the DC motor's V, REMUS's rad (the
    stern-plane angle δs, pac.core.vehicles.remus_pitch), in the summary's ``model`` entry;
    a unit that is not a string is refused naming the field and value."""
    motor = Path(__file__).parents[2] / "examples" / "dc_motor" / "dc_motor.toml"
    units = {name: scenario.load(name).model.control_unit
             for name in ("sim1", "remus-depth", "remus-depth-pitch", str(motor))}
    assert units == {"sim1": "V", "remus-depth": "rad", "remus-depth-pitch": "rad",
                     str(motor): "V"}
    sim = simulate(scenario.load("remus-depth", duration=0.5), mc=1, seed=0, compare=False)
    assert sim.summary["model"]["control_unit"] == "rad"
    assert_valid_summary(sim.summary)
    # its figures speak of it, not of the paper's AUV heading and J
    from pac.engine import figures

    fig = figures.control(sim)
    assert fig.get_suptitle() == "Fig. 2.  remus-depth: Desired vs. Adaptive Control Signals"
    assert fig.axes[0].get_ylabel() == "control u (rad)"
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert "desired (true Iyy, zg known), run 0" in labels, labels
    assert figures.orientation(sim).get_suptitle() == (
        "Fig. 5.  remus-depth Depth: Actual vs. Adaptive Estimate")
    with pytest.raises(ModelError, match=r"LinearModel.control_unit = 3: must be a string"):
        LinearModel(A=[[0.0]], B=[[1.0]], G=[[1.0]], H=[[1.0]], states=("x",),
                    control_unit=3)  # type: ignore[arg-type]
