"""The built-in vehicles beyond the paper's linear model (docs/models.md): the nonlinear heading
truth and its RK4 integration, and the REMUS depth plane of Prestero (2001), with the claims
of their scenarios over 100 runs.

References: RK4 applied to a linear ODE is exactly the degree-4 Taylor polynomial of e^{hA}
(Butcher, "Numerical methods for ordinary differential equations", 2016, §23: the stability
function of the classical method), written out below; the linear model's A x + B u
(pac.core.model.continuous_matrices, paper eq. 2) for the nonlinear truth without its
nonlinear terms; the claims are those the scenario files state in their headers.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_valid_summary

from pac.core import family, linear_model, model, scenario, vehicles
from pac.engine.loops import draw_noise
from pac.engine.simulate import simulate

PLANT = {"T": 0.3, "gain": 7680.0}
THETA = {"J": 2560.0, "C": 150.0}


def test_rk4_of_a_linear_ode_is_the_taylor_polynomial_of_the_exponential():
    A, b = model.continuous_matrices(THETA["J"], THETA["C"], **PLANT)
    x0, u, h = np.array([1.0, -2.0, 0.5]), 0.7, 0.01
    got = linear_model.rk4(lambda x, v: x @ A.T + v[..., None] * b, x0, np.array(u), h, 1)
    # the affine ODE as a linear one on [x, u]: RK4 is Σ_{j<=4} (h M)^j / j! exactly
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, b
    taylor = sum(np.linalg.matrix_power(h * M, j) / np.prod(np.arange(1, j + 1))
                 for j in range(5))
    np.testing.assert_allclose(got, (taylor @ np.r_[x0, u])[:3], rtol=1e-14, atol=1e-14)


def test_rk4_is_vectorized_over_leading_axes():
    rng = np.random.default_rng(0)
    x, u = rng.standard_normal((4, 5, 3)), rng.standard_normal((4, 5))
    plant = {**PLANT, "C_quadratic": 79.8, "u_saturation": 10.0}

    def f(x_: np.ndarray, u_: np.ndarray) -> np.ndarray:
        return vehicles.auv_heading_nonlinear(x_, u_, THETA, plant)

    batch = linear_model.rk4(f, x, u, 0.1, 10)
    for i in range(4):
        for j in range(5):
            np.testing.assert_array_equal(linear_model.rk4(f, x[i, j], u[i, j], 0.1, 10),
                                          batch[i, j])


def test_the_nonlinear_heading_without_its_nonlinear_terms_is_the_papers_model():
    A, b = model.continuous_matrices(THETA["J"], THETA["C"], **PLANT)
    rng = np.random.default_rng(1)
    x, u = rng.standard_normal((6, 3)) * 10, rng.standard_normal(6) * 30
    np.testing.assert_allclose(vehicles.auv_heading_nonlinear(x, u, THETA, PLANT),
                               x @ A.T + u[:, None] * b, rtol=1e-12, atol=1e-12)


def test_the_engine_integrates_the_nonlinear_truth():
    """x(k+1) = RK4(x(k), u(k)) + G w(k) for every recorded tick of the engine's runs."""
    sc = scenario.load("heading-nonlinear", duration=12.0)  # the 20° step at 10 s
    sim = simulate(sc, mc=2, seed=4, compare=False)
    step = family.nonlinear_step(sc)
    w = draw_noise(sc, 4, 2).w
    x, u = sim["x_true"], sim["u"]
    predicted = step(x[:, :-1], u[:, :-1], sc.true_theta()[0]) + w[:, :-1]
    np.testing.assert_allclose(predicted, x[:, 1:], rtol=1e-13, atol=1e-12)
    assert np.abs(u).max() > 10.0  # the saturation of the truth is reached


@pytest.mark.slow  # 100 Monte Carlo runs, as the paper's claims: in `make test`
def test_heading_nonlinear_claims():
    """heading-nonlinear.toml's header: over 100 runs the linear bank still identifies J0 and
    its cost stays within 5 % of the known-J linear controller's on the same vehicle."""
    s = simulate("heading-nonlinear", mc=100, seed=0).summary
    (seg,) = s["segments"]
    assert seg["true_id"] == "j1" and seg["time_to_p90_s"] is not None
    assert s["cost"]["adaptive_over_known_J"] < 1.05


@pytest.mark.slow  # 100 Monte Carlo runs, as the paper's claims: in `make test`
def test_remus_depth_claims():
    """remus-depth.toml's header: p >= 0.9 on the true I_yy within 45 s, cost within 1 % of
    the known-I_yy controller's, over 100 runs."""
    s = simulate("remus-depth", mc=100, seed=0).summary
    (seg,) = s["segments"]
    assert seg["true_id"] == "h2"
    assert seg["time_to_p90_s"] is not None and seg["time_to_p90_s"] <= 45.0
    assert s["cost"]["adaptive_over_known_J"] < 1.01
    assert s["model"]["states"] == ["pitch_rate", "pitch", "depth"]
    assert_valid_summary(s)


def test_remus_pitch_is_prestero_s_linearization():
    """At Prestero's coefficients the model's entries are his linear depth-plane terms:
    (I_yy − M_q̇) q̇ = M_uq U q − z_g W θ + M_uuδs U² δs, θ̇ = q, ż = −U θ."""
    c = vehicles.REMUS_PRESTERO_2001
    m = vehicles.remus_pitch({"Iyy": c["Iyy"], "zg": c["zg"]}, {})
    inertia = 3.45 + 4.88
    np.testing.assert_allclose(m.A, [[-2.0 * 1.54 / inertia, -0.0196 * 299.0 / inertia, 0.0],
                                     [1.0, 0.0, 0.0], [0.0, -1.54, 0.0]], rtol=1e-15)
    np.testing.assert_allclose(m.B[:, 0], [-6.15 * 1.54**2 / inertia, 0.0, 0.0], rtol=1e-15)


@pytest.mark.parametrize(("truth", "message"), [
    ("no_such.py:dxdt", r"'plant.truth' = 'no_such.py:dxdt': no file"),
    ("auv-heading-linear", r"'plant.truth' = 'auv-heading-linear': must be a built-in"),
])
def test_a_bad_truth_names_the_field(tmp_path, truth: str, message: str):
    path = tmp_path / "s.toml"
    path.write_text(f'[plant]\ntruth = "{truth}"\n\n[hypotheses]\nJ_factors = [1, 2]\n\n'
                    "[[truth]]\nJ = 2560.0\n")
    with pytest.raises(scenario.ScenarioError, match=message):
        scenario.load(path)
