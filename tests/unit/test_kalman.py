"""Kalman steps and the innovation log-likelihood of paper eqs. (7)–(9).

References: a textbook predict/update Kalman filter written below in plain numpy (standard form
P = (I − KH)P⁻, K = P⁻Hᵀ S⁻¹ with the inverse, as in Simon, *Optimal State Estimation*,
eqs. 5.19), scipy.stats.norm.logpdf and scipy.stats.multivariate_normal.logpdf for the Gaussian
likelihood of eq. (7), of one output and of p = 2.
"""

from __future__ import annotations

import numpy as np
import pytest

from pac.core import kalman, model

N_STATE = 3


def random_stable_system(rng: np.random.Generator, n: int = N_STATE, p: int = 1):
    """Φ with spectral radius 0.95, G, a PSD Q_d of full rank, H (p, n), R (p, p)."""
    Phi = rng.standard_normal((n, n))
    Phi *= 0.95 / np.max(np.abs(np.linalg.eigvals(Phi)))
    G = rng.standard_normal(n)
    Lq = rng.standard_normal((n, n))
    Qd = 0.1 * Lq @ Lq.T + 1e-3 * np.eye(n)
    Hm = rng.standard_normal((p, n))
    Lr = rng.standard_normal((p, p))
    R = np.array([[0.2]]) if p == 1 else 0.1 * Lr @ Lr.T + 0.05 * np.eye(p)
    return Phi, G, Qd, Hm, R


def textbook_step(x, P, z, u_prev, Phi, G, Qd, H, R, first):
    """Textbook predict / update (standard, non-Joseph covariance update), z (p,)."""
    if first:
        x_pred, P_pred = x, P
    else:
        x_pred = Phi @ x + G * u_prev
        P_pred = Phi @ P @ Phi.T + Qd
    S = H @ P_pred @ H.T + R
    K = P_pred @ H.T @ np.linalg.inv(S)
    nu = np.atleast_1d(z) - H @ x_pred
    x_new = x_pred + K @ nu
    P_new = (np.eye(len(x)) - K @ H) @ P_pred
    ll = -0.5 * (np.log(np.linalg.det(2 * np.pi * S)) + nu @ np.linalg.inv(S) @ nu)
    return x_new, P_new, ll


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
@pytest.mark.parametrize("p", [1, 2])
def test_step_equals_textbook_over_thousands_of_steps(p: int):
    """kalman.step (Joseph form) vs the textbook filter on a random stable system for 3000
    ticks, both fed the same simulated measurements and controls, of one and of two outputs."""
    rng = np.random.default_rng(1)
    Phi, G, Qd, Hm, R = random_stable_system(rng, p=p)
    n = N_STATE
    x_true = rng.standard_normal(n)
    x0 = np.zeros(n)
    P0 = np.diag([1.0, 0.5, 0.2])
    x_a, P_a = x0.copy(), P0.copy()
    x_b, P_b = x0.copy(), P0.copy()
    u_prev = 0.0
    Lq = np.linalg.cholesky(Qd)
    worst = 0.0
    for k in range(3000):
        z = Hm @ x_true + np.linalg.cholesky(R) @ rng.standard_normal(p)
        x_a, P_a, ll_a = kalman.step(x_a, P_a, z, u_prev, Phi, G, Qd, Hm, R, first=k == 0)
        x_b, P_b, ll_b = textbook_step(x_b, P_b, z, u_prev, Phi, G, Qd, Hm, R, k == 0)
        np.testing.assert_allclose(x_a, x_b, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(P_a, P_b, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ll_a, ll_b, rtol=1e-10, atol=1e-11)
        worst = max(worst, float(np.max(np.abs(x_a - x_b))))
        u = float(np.sin(0.01 * k))
        x_true = Phi @ x_true + G * u + Lq @ rng.standard_normal(n)
        u_prev = u
    assert worst < 1e-10


def test_first_tick_skips_prediction():
    """At k = 0 the prior is (x̂0, P0) itself (docs/architecture.md §4): the model and u are not
    used."""
    rng = np.random.default_rng(2)
    Phi, G, Qd, Hm, R = random_stable_system(rng)
    x0, P0 = np.array([1.0, -2.0, 0.5]), np.diag([2.0, 1.0, 0.5])
    a = kalman.step(x0, P0, np.array([3.0]), 100.0, Phi, G, Qd, Hm, R, first=True)
    b = kalman.step(x0, P0, np.array([3.0]), -5.0, 7 * Phi, 3 * G, 2 * Qd, Hm, R, first=True)
    ref = textbook_step(x0, P0, 3.0, 0.0, Phi, G, Qd, Hm, R, True)
    for got in (a, b):
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-14)


def test_covariance_sequence_equals_stepping():
    """covariance_sequence (gains, S, P per tick) vs kalman.step run tick by tick with a
    time-varying model; Φ[k−1] predicts into tick k. The gain is read off step() as the update of
    x̂⁻ = 0 by ν = 1, and S from ℓ at ν = 0: ℓ = −½ ln(2πS)."""
    rng = np.random.default_rng(3)
    steps = 200
    Phi_seq = np.stack([random_stable_system(rng)[0] for _ in range(steps)])
    _, _, Qd, Hm, R = random_stable_system(rng)
    P0 = np.diag([1.0, 0.3, 0.1])
    gains, S_seq, P_seq = kalman.covariance_sequence(Phi_seq, Qd, Hm, R, P0)
    assert gains.shape == (steps, 3, 1) and S_seq.shape == (steps, 1, 1)
    assert P_seq.shape == (steps, 3, 3)
    P = P0
    zero_G = np.zeros(3)
    for k in range(steps):
        Phi_prev = Phi_seq[k - 1] if k > 0 else Phi_seq[0]
        # x̂ = 0, u = 0: x̂⁻ = 0, so z = 1 gives ν = 1 and x̂ = K; z = 0 gives ℓ = −½ ln(2πS).
        x_gain, P_next, _ = kalman.step(np.zeros(3), P, np.ones(1), 0.0, Phi_prev, zero_G, Qd,
                                        Hm, R, first=k == 0)
        _, _, ll0 = kalman.step(np.zeros(3), P, np.zeros(1), 0.0, Phi_prev, zero_G, Qd, Hm, R,
                                first=k == 0)
        np.testing.assert_allclose(gains[k, :, 0], x_gain, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(S_seq[k, 0, 0], np.exp(-2 * ll0) / (2 * np.pi), rtol=1e-12)
        np.testing.assert_allclose(P_seq[k], P_next, rtol=1e-12, atol=1e-15)
        P = P_next


def test_covariance_sequence_batched_over_filters():
    """Leading filter axis (F, S, n, n) equals running each filter alone."""
    rng = np.random.default_rng(4)
    F, steps = 3, 50
    Phi = np.stack([
        np.broadcast_to(random_stable_system(rng)[0], (steps, 3, 3)) for _ in range(F)
    ])
    _, _, Qd, Hm, R = random_stable_system(rng)
    P0 = np.eye(3)
    gains, S_seq, P_seq = kalman.covariance_sequence(Phi, Qd, Hm, R, P0)
    assert gains.shape == (F, steps, 3, 1)
    for f in range(F):
        g1, s1, p1 = kalman.covariance_sequence(Phi[f], Qd, Hm, R, P0)
        np.testing.assert_allclose(gains[f], g1, rtol=1e-14, atol=1e-16)
        np.testing.assert_allclose(S_seq[f], s1, rtol=1e-14)
        np.testing.assert_allclose(P_seq[f], p1, rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize("S", [0.01, 0.1, 1.0, 37.5])
def test_innovation_loglik_equals_gaussian_logpdf(S):
    """ℓ = log N(ν; 0, S), reference scipy.stats.norm.logpdf(ν, 0, √S) (eq. 7 with its
    normalization)."""
    from scipy import stats  # here: every xdist worker imports every test module

    nu = np.linspace(-5.0, 5.0, 41) * np.sqrt(S)
    got = kalman.innovation_loglik(nu[:, None], np.full((nu.size, 1, 1), S))
    np.testing.assert_allclose(got, stats.norm.logpdf(nu, 0.0, np.sqrt(S)), rtol=1e-13,
                               atol=1e-13)


def test_innovation_loglik_of_two_outputs_equals_multivariate_logpdf():
    """ℓ = −½ (p ln 2π + ln det S + νᵀ S⁻¹ ν) = log N(ν; 0, S) for p = 2, reference
    scipy.stats.multivariate_normal.logpdf; its offset is −½ ln det(2πS)."""
    from scipy import stats

    rng = np.random.default_rng(8)
    L = rng.standard_normal((2, 2))
    S = L @ L.T + 0.3 * np.eye(2)
    nu = rng.standard_normal((25, 2)) * 3.0
    got = kalman.innovation_loglik(nu, np.broadcast_to(S, (25, 2, 2)))
    ref = stats.multivariate_normal(np.zeros(2), S).logpdf(nu)
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(kalman.loglik_offset(S), stats.multivariate_normal(
        np.zeros(2), S).logpdf(np.zeros(2)), rtol=1e-13)
    np.testing.assert_allclose(2.0 * kalman.half_precision(S), np.linalg.inv(S), rtol=1e-13)


def test_innovation_and_variance_match_eqs_8_9():
    """ν = z − H x̂⁻ (eq. 8), S = H P⁻ Hᵀ + R (eq. 9) for the paper's H = [1, 0, 0]."""
    P = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 0.5]])
    H, R = model.MEASUREMENT_MATRIX, np.array([[0.1]])
    assert kalman.innovation_variance(P, H, R) == pytest.approx(np.array([[2.1]]))
    assert kalman.innovation(np.array([5.0]), np.array([4.25, 9.0, 9.0]), H) == (
        pytest.approx(np.array([0.75]))
    )


def test_joseph_form_is_symmetric_psd_and_equals_standard_form_at_optimal_gain():
    """Joseph form (I − KH)P⁻(I − KH)ᵀ + KRKᵀ: symmetric PSD for any gain; equals (I − KH)P⁻
    at the optimal gain K = P⁻Hᵀ/S; and for a suboptimal gain it exceeds the optimal P (PSD
    difference), which the standard form would not reproduce."""
    rng = np.random.default_rng(5)
    Hm, R = model.MEASUREMENT_MATRIX, np.array([[0.1]])
    h, r = Hm[0], 0.1
    for _ in range(500):
        L = rng.standard_normal((3, 3)) * rng.choice([1e-3, 1.0, 1e3])
        P_pred = L @ L.T
        S = kalman.innovation_variance(P_pred, Hm, R)
        K_opt = kalman.kalman_gain(P_pred, Hm, S)
        P_opt = kalman.update_covariance(P_pred, K_opt, Hm, R)
        scale = np.max(np.abs(P_pred)) + r
        np.testing.assert_allclose(P_opt, (np.eye(3) - K_opt @ Hm) @ P_pred,
                                   rtol=1e-8, atol=1e-10 * scale)
        K_bad = K_opt + rng.standard_normal((3, 1))
        for K in (K_opt, K_bad):
            P = kalman.update_covariance(P_pred, K, Hm, R)
            np.testing.assert_allclose(P, P.T, rtol=0, atol=1e-13 * scale)
            assert np.min(np.linalg.eigvalsh(P)) >= -1e-12 * scale
        IKH = np.eye(3) - np.outer(K_bad, h)
        P_bad = kalman.update_covariance(P_pred, K_bad, Hm, R)
        np.testing.assert_allclose(P_bad, IKH @ P_pred @ IKH.T + r * np.outer(K_bad, K_bad),
                                   rtol=1e-10, atol=1e-12 * scale)
        assert np.min(np.linalg.eigvalsh(P_bad - P_opt)) >= -1e-9 * scale


def test_step_batched_over_runs_sharing_a_model():
    """A stack x (m, n) of runs sharing (Φ, P): each row equals the unbatched step."""
    rng = np.random.default_rng(6)
    Phi, G, Qd, Hm, R = random_stable_system(rng)
    m = 7
    x = rng.standard_normal((m, 3))
    z, u = rng.standard_normal((m, 1)), rng.standard_normal(m)
    P = np.diag([1.0, 2.0, 3.0])
    xb, Pb, llb = kalman.step(x, P, z, u, Phi, G, Qd, Hm, R)
    assert xb.shape == (m, 3) and llb.shape == (m,)
    for i in range(m):
        x1, P1, ll1 = kalman.step(x[i], P, z[i], u[i], Phi, G, Qd, Hm, R)
        np.testing.assert_allclose(xb[i], x1, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(Pb, P1, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(llb[i], ll1, rtol=1e-14)


def test_step_batched_over_filters_equals_per_item():
    """Filter-major layout of the module docstring: x (F, m, n), Φ (F, n, n), G (F, 1, n),
    P (F, n, n), z and u (F, m). Each (f, i) must equal the unbatched step."""
    rng = np.random.default_rng(7)
    F, m = 3, 2
    systems = [random_stable_system(rng) for _ in range(F)]
    Phi = np.stack([s[0] for s in systems])
    G = np.stack([s[1] for s in systems])[:, None, :]
    _, _, Qd, _, R = systems[0]
    Hm = model.MEASUREMENT_MATRIX
    P = np.stack([np.diag([1.0, 0.5, 0.2]) * (f + 1) for f in range(F)])
    x = rng.standard_normal((F, m, 3))
    z, u = rng.standard_normal((F, m, 1)), rng.standard_normal((F, m))
    xb, Pb, llb = kalman.step(x, P, z, u, Phi, G, Qd, Hm, R)
    assert xb.shape == (F, m, 3) and Pb.shape == (F, 3, 3) and llb.shape == (F, m)
    for f in range(F):
        for i in range(m):
            x1, P1, ll1 = kalman.step(x[f, i], P[f], z[f, i], u[f, i], Phi[f], G[f, 0], Qd, Hm, R)
            np.testing.assert_allclose(xb[f, i], x1, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(Pb[f], P1, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(llb[f, i], ll1, rtol=1e-13)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_worker_filter_equals_numpy_step_over_thousands_of_steps():
    """The worker's tick (``pac.workers.hypothesis.HypothesisFilter``: the affine map of
    ``pac.core.chain`` on plain floats, with the offline covariance) equals this module's
    numpy ``step`` carrying P online, plus ``lqg.control``, to 1e-12 (relative, rounding; u
    relative to the sum of its terms' magnitudes, the scale its rounding has: the offline P
    holds once converged to 1e-15, and u = −L(x̂ − x_ref) can cancel by 1e3 on these random
    inputs): every hypothesis of sim1 over 3000 ticks (past the horizon onto the steady
    gains) of random z, u and ψ_cmd, and after a hand-off at tick 1000 to an arbitrary
    estimate."""
    from pac.core import bank, lqg, scenario
    from pac.workers.hypothesis import HypothesisFilter

    sc = scenario.load("sim1")
    rng = np.random.default_rng(17)
    n = 3000
    assert n > sc.steps
    zs, us, psis = (rng.normal(0.0, s, n) for s in (30.0, 100.0, 45.0))
    for h, seq in zip(sc.hypotheses, bank.hypothesis_sequences(sc), strict=True):
        f = HypothesisFilter(sc, h, seq)
        Phi, G = model.discrete_model(h.J, h.C, sc.T, sc.gain, sc.dt)
        Qd = bank.noise_covariance(sc)
        x, P = np.asarray(sc.x0_hat, dtype=float), np.array(sc.P0, dtype=float)
        for k in range(n):
            if k == 1000:
                x = np.array([12.0, -0.4, 0.03])
                f.hand_off(k - 1, x)
                P = seq.covariance(k - 1)
            x, P, ll = kalman.step(x, P, zs[k:k + 1], us[k], Phi, G, Qd,
                                   model.MEASUREMENT_MATRIX, np.array([[sc.R]]),
                                   first=(k == 0))
            x_ref = np.array([psis[k], 0.0, 0.0])
            u = lqg.control(x, seq.gain(k), x_ref)
            out = f.step(k, float(zs[k]), float(us[k]), float(psis[k]))
            np.testing.assert_allclose(out.x, x, rtol=1e-12, atol=1e-12, err_msg=f"x, {k}")
            np.testing.assert_allclose(out.P, P, rtol=1e-12, atol=1e-12, err_msg=f"P, {k}")
            np.testing.assert_allclose(out.loglik, ll, rtol=1e-12, atol=1e-12,
                                       err_msg=f"ℓ, {k}")
            terms = float(np.sum(np.abs(seq.gain(k) * (x - x_ref))))
            np.testing.assert_allclose(out.u, u, rtol=0.0, atol=1e-12 * max(1.0, terms),
                                       err_msg=f"u, {k}")
