"""Posterior (eq. 6, log domain, floor, alive masks, Markov prior) and fusion (eq. 5).

References: Bayes' rule computed directly in linear space on moderate values; the floor formula
p = max(p, ε)/Σ max(p, ε) of docs/architecture.md §4; the symmetric switching chain T_ii = 1 − s,
T_ij = s/(n − 1); explicit per-filter loops for the fused estimate and covariance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pac.core import partition as pt

#: Local settings (not a global profile, which would change other modules' hypothesis tests).
FAST = settings(max_examples=60, deadline=None)

n_hyp = st.integers(min_value=2, max_value=8)
moderate = st.floats(min_value=-30.0, max_value=30.0, allow_nan=False)
floors = st.sampled_from([1e-6, 1e-4, 1e-3, 1e-2, 0.05])


@st.composite
def log_probs(draw, n=None, batch=()):
    """A normalized log-probability vector (or batch of them) over n hypotheses."""
    n = draw(n_hyp) if n is None else n
    w = draw(hnp.arrays(float, (*batch, n), elements=moderate))
    return w - np.log(np.sum(np.exp(w), axis=-1, keepdims=True))


@st.composite
def prior_and_loglik(draw):
    n = draw(n_hyp)
    b = draw(st.integers(min_value=1, max_value=4))
    logp = draw(log_probs(n=n, batch=(b,)))
    ll = draw(hnp.arrays(float, (b, n), elements=moderate))
    return logp, ll


def assert_recovered(p: float, n: int, floor: float, evidence: float) -> None:
    """A hypothesis favoured by e^evidence per tick holds all but the floors of the others:
    p = (1 − δ)/(1 − δ + (n − 1)ε), where δ ≤ (n − 1)ε·e^−evidence is the Bayes mass the others
    carry before each floor. So 1/(1 + (n − 1)ε)·(1 − δ_max) ≤ p ≤ 1/(1 + (n − 1)ε)."""
    top = 1.0 / (1.0 + (n - 1) * floor)
    delta_max = (n - 1) * floor * math.exp(-evidence)
    assert top * (1.0 - delta_max) * (1 - 1e-12) <= p <= top * (1 + 1e-12)


# ---------------------------------------------------------------- normalization and Bayes


@FAST
@given(hnp.arrays(float, st.tuples(st.integers(1, 4), n_hyp),
                  elements=st.floats(-1e6, 1e3, allow_nan=False)))
def test_normalize_log_sums_to_one(logw):
    out = pt.normalize_log(logw)
    assert np.all(np.isfinite(out))
    # log values of size |ℓ| carry an absolute rounding of ~|ℓ|·2⁻⁵², which is the relative
    # error it puts on p.
    tol = 1e-14 + 4e-16 * logw.shape[-1] * (1.0 + np.max(np.abs(logw)))
    np.testing.assert_allclose(np.sum(np.exp(out), axis=-1), 1.0, rtol=tol)
    # Ratios are kept: log w_i − log w_j unchanged.
    np.testing.assert_allclose(out - out[..., :1], logw - logw[..., :1], rtol=1e-12, atol=1e-9)


@FAST
@given(prior_and_loglik(), st.floats(-1e3, 1e3, allow_nan=False), floors)
def test_invariant_to_constant_added_to_logliks(pl, c, floor):
    """Eq. (6) depends on likelihood ratios only: ℓ_i + c gives the same posterior."""
    logp, ll = pl
    a = np.exp(pt.posterior_update(logp, ll, floor=floor))
    b = np.exp(pt.posterior_update(logp, ll + c, floor=floor))
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


@FAST
@given(prior_and_loglik())
def test_floor_zero_is_exact_bayes(pl):
    """floor = 0: p_i ∝ p_i(k−1)·L_i, computed here in linear space (values are moderate)."""
    logp, ll = pl
    got = np.exp(pt.posterior_update(logp, ll, floor=0.0))
    w = np.exp(logp) * np.exp(ll)
    np.testing.assert_allclose(got, w / w.sum(axis=-1, keepdims=True), rtol=1e-10, atol=1e-300)


@FAST
@given(prior_and_loglik(), floors)
def test_floor_semantics(pl, floor):
    """After the floor: the formula p = max(p, ε)/Σ max(p, ε) applied to the exact Bayes
    posterior, every p ≥ ε/(1 + Hε), and Σp = 1."""
    logp, ll = pl
    H = logp.shape[-1]
    got = np.exp(pt.posterior_update(logp, ll, floor=floor))
    w = np.exp(logp + ll - np.max(logp + ll, axis=-1, keepdims=True))
    bayes = w / w.sum(axis=-1, keepdims=True)
    floored = np.maximum(bayes, floor)
    np.testing.assert_allclose(got, floored / floored.sum(axis=-1, keepdims=True),
                               rtol=1e-10, atol=1e-300)
    assert np.all(got >= floor / (1 + H * floor) * (1 - 1e-12))
    np.testing.assert_allclose(got.sum(axis=-1), 1.0, rtol=1e-12)


@FAST
@given(n_hyp, floors, st.sampled_from([0.0, -1e6]))
def test_no_underflow_at_huge_negative_logliks(n, floor, shift):
    """ℓ_0 = shift − 1e6 against ℓ_i = shift for the others (shift = −1e6 puts every ℓ at −1e6
    or below): a linear-space posterior would underflow to exactly 0 (filterpy issues #69/#70).
    Here it stays finite, the beaten hypothesis sits at the floor, ε/(1 + ε) (Bayes gives it 0
    to double precision, the others 1/(n − 1) ≥ ε), and comes back to dominate after
    favourable evidence."""
    logp = pt.uniform_log_prior(n)
    ll = np.full(n, shift)
    ll[0] = shift - 1e6
    logp = pt.posterior_update(logp, ll, floor=floor)
    assert np.all(np.isfinite(logp))
    p = np.exp(logp)
    assert p[0] == pytest.approx(floor / (1 + floor), rel=1e-9)
    np.testing.assert_allclose(p[1:], (1 / (n - 1)) / (1 + floor), rtol=1e-9)
    good = np.full(n, shift)
    good[0] = shift + 5.0  # each tick hypothesis 0 explains the data e⁵ times better
    for _ in range(20):
        logp = pt.posterior_update(logp, good, floor=floor)
        assert np.all(np.isfinite(logp))
    assert_recovered(np.exp(logp[0]), n, floor, evidence=5.0)


def test_without_floor_a_beaten_hypothesis_needs_as_much_evidence_back():
    """Contrast (why the floor exists, docs/architecture.md §4): with ε = 0 the −1e6 nats must be
    repaid."""
    logp = pt.uniform_log_prior(4)
    logp = pt.posterior_update(logp, np.array([-1e6, 0.0, 0.0, 0.0]), floor=0.0)
    # log(1/4) − 1e6 − log(3/4): Bayes by hand
    assert logp[0] == pytest.approx(-1e6 - math.log(3.0), rel=1e-14)
    for _ in range(50):
        logp = pt.posterior_update(logp, np.array([5.0, 0.0, 0.0, 0.0]), floor=0.0)
    assert np.exp(logp[0]) < 1e-100
    assert np.isfinite(logp[0])


@FAST
@given(n_hyp, floors)
def test_zero_probability_hypothesis_comes_back_under_floor(n, floor):
    """A hypothesis at probability exactly 0 (log −inf) is raised to the floor."""
    logp = np.full(n, -np.log(n - 1))
    logp[1] = -np.inf
    out = pt.posterior_update(logp, np.zeros(n), floor=floor)
    assert np.all(np.isfinite(out))
    assert np.exp(out[1]) == pytest.approx(floor / (1 + floor), rel=1e-12)
    good = np.zeros(n)
    good[1] = 5.0
    for _ in range(20):
        out = pt.posterior_update(out, good, floor=floor)
    assert_recovered(np.exp(out[1]), n, floor, evidence=5.0)


@FAST
@given(prior_and_loglik(), floors)
def test_posterior_rows_sum_to_one(pl, floor):
    logp, ll = pl
    out = pt.posterior_update(logp, ll, floor=floor)
    np.testing.assert_allclose(np.exp(out).sum(axis=-1), 1.0, rtol=1e-12)


def test_floor_zero_returns_input_unchanged():
    logp = np.log(np.array([0.5, 0.5 - 1e-9, 1e-9]))
    assert pt.apply_floor(logp, 0.0) is logp


# ---------------------------------------------------------------- alive masks


@st.composite
def with_alive(draw):
    logp, ll = draw(prior_and_loglik())
    alive = draw(hnp.arrays(bool, logp.shape))
    for row in alive:  # at least one alive per row
        if not row.any():
            row[draw(st.integers(0, len(row) - 1))] = True
    return logp, ll, alive


@FAST
@given(with_alive(), st.sampled_from([0.0, 1e-3, 1e-2]))
def test_alive_mask_renormalizes_over_live_hypotheses(data, floor):
    """Dead hypotheses get −inf (p = 0); the live ones are exactly Bayes + floor over the live
    sub-vector alone."""
    logp, ll, alive = data
    out = pt.posterior_update(logp, ll, floor=floor, alive=alive)
    assert np.all(np.isneginf(out[~alive]))
    p = np.exp(out)
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, rtol=1e-12)
    for b in range(logp.shape[0]):
        a = alive[b]
        sub = pt.posterior_update(logp[b, a], ll[b, a], floor=floor)
        np.testing.assert_allclose(p[b, a], np.exp(sub), rtol=1e-12, atol=1e-300)
        # and by hand in linear space
        w = np.exp(logp[b, a] + ll[b, a] - np.max(logp[b, a] + ll[b, a]))
        w = w / w.sum()
        if floor > 0:
            w = np.maximum(w, floor)
            w = w / w.sum()
        np.testing.assert_allclose(p[b, a], w, rtol=1e-10, atol=1e-300)


def test_normalize_log_row_without_alive_hypothesis_is_all_neg_inf():
    """Documented in normalize_log: a row with no alive hypothesis comes back all −inf; the
    other rows are unaffected."""
    logw = np.zeros((2, 3))
    alive = np.array([[True, False, True], [False, False, False]])
    out = pt.normalize_log(logw, alive)
    np.testing.assert_allclose(out[0], [math.log(0.5), -np.inf, math.log(0.5)])
    assert np.all(np.isneginf(out[1]))


def test_posterior_update_row_without_alive_hypothesis_with_floor():
    logp = pt.uniform_log_prior(3, (2,))
    alive = np.array([[True, False, True], [False, False, False]])
    out = pt.posterior_update(logp, np.zeros((2, 3)), floor=1e-3, alive=alive)
    np.testing.assert_allclose(np.exp(out[0]), [0.5, 0.0, 0.5], rtol=1e-12)
    assert np.all(np.isneginf(out[1]))


# ---------------------------------------------------------------- Markov prior


@FAST
@given(n_hyp, st.one_of(st.just(0.0), st.floats(1e-12, 0.9)))
def test_markov_prior_rows_of_the_chain(n, s):
    """A point mass on j moves to row j of T: T_jj = 1 − s, T_ji = s/(n − 1)."""
    for j in range(n):
        logp = np.full(n, -np.inf)
        logp[j] = 0.0
        with np.errstate(divide="ignore"):
            out = np.exp(pt.markov_prior(logp, s))
        row = np.full(n, s / (n - 1))
        row[j] = 1.0 - s
        np.testing.assert_allclose(out, row, rtol=1e-12, atol=1e-300)


@FAST
@given(log_probs(batch=(3,)), st.one_of(st.just(0.0), st.floats(1e-12, 0.9)))
def test_markov_prior_equals_matrix_product(logp, s):
    n = logp.shape[-1]
    T = np.full((n, n), s / (n - 1))
    np.fill_diagonal(T, 1 - s)
    out = np.exp(pt.markov_prior(logp, s))
    np.testing.assert_allclose(out, np.exp(logp) @ T, rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(out.sum(axis=-1), 1.0, rtol=1e-12)


@FAST
@given(log_probs(batch=(2,)))
def test_markov_prior_zero_switching_is_identity(logp):
    np.testing.assert_array_equal(pt.markov_prior(logp, 0.0), logp)


def test_posterior_update_applies_markov_prior_before_bayes():
    logp = np.log(np.array([0.7, 0.2, 0.1]))
    ll = np.array([-1.0, 0.5, 0.0])
    s = 0.05
    T = np.full((3, 3), s / 2)
    np.fill_diagonal(T, 1 - s)
    w = (np.exp(logp) @ T) * np.exp(ll)
    got = np.exp(pt.posterior_update(logp, ll, floor=0.0, switch_probability=s))
    np.testing.assert_allclose(got, w / w.sum(), rtol=1e-12)


# ---------------------------------------------------------------- enter at floor


@FAST
@given(log_probs(), st.sampled_from([0.0, 1e-3, 1e-2]), st.data())
def test_enter_at_floor(logp, floor, data):
    """The (re)joining hypothesis gets ε (1/n when ε = 0); the others keep their ratios and
    share 1 − ε."""
    n = logp.shape[-1]
    idx = data.draw(st.integers(0, n - 1))
    start = logp.copy()
    start[idx] = -np.inf  # it was dead
    out = np.exp(pt.enter_at_floor(start, idx, floor))
    p_new = floor if floor > 0 else 1.0 / n
    assert out[idx] == pytest.approx(p_new, rel=1e-12)
    others = np.arange(n) != idx
    ref = np.exp(start[others] - np.max(start[others]))
    np.testing.assert_allclose(out[others], (1 - p_new) * ref / ref.sum(), rtol=1e-12)
    assert out.sum() == pytest.approx(1.0, rel=1e-12)


def test_enter_at_floor_keeps_dead_hypotheses_dead():
    with np.errstate(divide="ignore"):
        logp = np.log(np.array([0.6, 0.0, 0.4, 0.0]))
    out = np.exp(pt.enter_at_floor(logp, 3, 1e-3))
    np.testing.assert_allclose(out, [0.6 * 0.999, 0.0, 0.4 * 0.999, 1e-3], rtol=1e-12)


@FAST
@given(n_hyp, st.integers(1, 4), floors, st.integers(0, 2**32 - 1),
       st.sampled_from([1.0, 1e3, 1e6]))
def test_floored_update_equals_posterior_update(n, b, floor, seed, scale):
    """The engine's linear-domain eq. (6) + floor, bank-major (n, b), on likelihoods given as
    g_i e^(−q_i), equals the log-domain posterior_update on ℓ = ln g − q over several ticks —
    q up to 1e6 too (every e^(−q) underflows), where only the floor keeps the sum positive."""
    rng = np.random.default_rng(seed)
    logp = pt.uniform_log_prior(n, (b,))
    p = np.exp(logp).T.copy()
    # Both domains subtract exponents of size ~scale: each carries a rounding error of a few
    # ulp of scale, i.e. a relative error of that size in e^(−q), compounding over the ticks
    # (5e-11 at scale 1e6; 1e-12 alone is below float64's resolution of q there).
    rtol = 1e-12 + 5 * 8 * np.finfo(float).eps * scale
    for _ in range(5):
        S = rng.uniform(0.1, 5.0, (n, 1))
        q = scale * rng.uniform(0.0, 1.0, (n, b))
        norm = (2 * np.pi * S) ** -0.5
        logp = pt.posterior_update(logp, (np.log(norm) - q).T, floor=floor)
        out = np.empty_like(p)
        got = pt.floored_update(p, q.copy(), norm, floor, out=out)
        assert got is out
        np.testing.assert_allclose(out, np.exp(logp).T, rtol=rtol, atol=1e-300)
        p = out
    assert np.all(p >= floor / (1 + n * floor) * (1 - 1e-12))


# ---------------------------------------------------------------- fusion (eq. 5)


@st.composite
def bank_state(draw):
    b = draw(st.integers(1, 3))
    n = draw(n_hyp)
    p = np.exp(draw(log_probs(n=n, batch=(b,))))
    if draw(st.booleans()):
        p[..., 0] = 0.0  # a dead hypothesis carries p = 0
        p = p / p.sum(axis=-1, keepdims=True)
    x = draw(hnp.arrays(float, (b, n, 3), elements=st.floats(-50, 50)))
    L = draw(hnp.arrays(float, (b, n, 3, 3), elements=st.floats(-3, 3)))
    P = L @ np.swapaxes(L, -1, -2)
    u = draw(hnp.arrays(float, (b, n), elements=st.floats(-100, 100)))
    return p, x, P, u


@FAST
@given(bank_state())
def test_fuse_control_equals_loop(state):
    p, _, _, u = state
    got = pt.fuse_control(p, u)
    for b in range(p.shape[0]):
        ref = sum(p[b, i] * u[b, i] for i in range(p.shape[1]))
        assert got[b] == pytest.approx(ref, rel=1e-12, abs=1e-10)


@FAST
@given(bank_state())
def test_fuse_control_on_axis_0_into_out(state):
    """The engine's bank-major call: hypotheses on axis 0, written into a given array."""
    p, x, _, u = state
    out = np.empty(p.shape[0])
    assert pt.fuse_control(p.T, u.T, axis=0, out=out) is out
    np.testing.assert_array_equal(out, pt.fuse_control(p, u))
    xf = np.empty((3, p.shape[0]))
    pt.fuse_control(p.T[:, None], x.transpose(1, 2, 0), axis=0, out=xf)
    np.testing.assert_allclose(xf.T, pt.fuse_estimate(p, x, np.zeros((*x.shape, 3)))[0],
                               rtol=1e-12, atol=1e-12)


@FAST
@given(bank_state())
def test_fuse_estimate_equals_loop(state):
    """x̂ = Σ p_i x̂_i; P = Σ p_i (P_i + (x̂_i − x̂)(x̂_i − x̂)ᵀ), each filter's P_i paired with
    its own mean difference (the filterpy pitfall pairs state components with filters)."""
    p, x, P, _ = state
    xf, Pf = pt.fuse_estimate(p, x, P)
    for b in range(p.shape[0]):
        x_ref = np.zeros(3)
        for i in range(p.shape[1]):
            x_ref += p[b, i] * x[b, i]
        P_ref = np.zeros((3, 3))
        for i in range(p.shape[1]):
            d = x[b, i] - x_ref
            P_ref += p[b, i] * (P[b, i] + np.outer(d, d))
        np.testing.assert_allclose(xf[b], x_ref, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(Pf[b], P_ref, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(Pf[b], Pf[b].T, rtol=1e-12, atol=1e-10)


def test_fuse_estimate_hand_example():
    """Two filters, p = (0.25, 0.75): x̂ = (1.5, 0, 0); spread adds p₁p₂(Δ)² = 0.1875·4."""
    p = np.array([0.25, 0.75])
    x = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    P = np.stack([np.eye(3), 2 * np.eye(3)])
    xf, Pf = pt.fuse_estimate(p, x, P)
    np.testing.assert_allclose(xf, [1.5, 0.0, 0.0], rtol=1e-15)
    expected = np.diag([0.25 + 1.5 + 0.75, 1.75, 1.75])  # 0.25·1 + 0.75·2 (+ 0.75 on ψ)
    np.testing.assert_allclose(Pf, expected, rtol=1e-14)


@st.composite
def one_replica_tick(draw):
    """One replica's tick: its bank's log p(k−1) (some hypotheses out: −inf), the reports'
    ℓ, who reported (alive) and whose token is up without a report (held)."""
    n = draw(n_hyp)
    logp = draw(log_probs(n=n))
    out = draw(hnp.arrays(bool, n))
    logp = np.where(out & ~np.all(out), -np.inf, logp)
    ll = draw(hnp.arrays(float, n, elements=moderate))
    alive = draw(hnp.arrays(bool, n))
    held = draw(hnp.arrays(bool, n)) & ~alive & np.isfinite(logp)
    return logp, ll, alive, held


@FAST
@given(one_replica_tick(), st.sampled_from([0.0, 1e-3, 0.05]),
       st.sampled_from([0.0, 0.01, 0.2]))
def test_posterior_update_floats_equals_the_numpy_update(tick, floor, s):
    """Reference: :func:`posterior_update` (numpy, log domain) on the same tick, to 1e-12."""
    logp, ll, alive, held = tick
    ref = pt.posterior_update(logp, ll, floor=floor, switch_probability=s, alive=alive,
                              held=held)
    got = pt.posterior_update_floats(logp.tolist(), ll.tolist(), floor=floor,
                                     switch_probability=s, alive=alive.tolist(),
                                     held=held.tolist())
    np.testing.assert_array_equal(np.isneginf(got), np.isneginf(ref))
    np.testing.assert_allclose(np.exp(got), np.exp(ref), rtol=1e-12, atol=1e-15)


@FAST
@given(one_replica_tick(), st.integers(min_value=0, max_value=2**31 - 1))
def test_fuse_floats_equals_the_numpy_fusion(tick, seed):
    """Reference: :func:`normalize_log` over alive, :func:`fuse_control` and
    :func:`fuse_estimate` (numpy), then ½(P + Pᵀ), to 1e-12."""
    logp, _, alive, _ = tick
    rng = np.random.default_rng(seed)
    n = len(logp)
    u, x = rng.normal(size=n) * 50, rng.normal(size=(n, 3)) * 10
    A = rng.normal(size=(n, 3, 3))
    P = A @ np.swapaxes(A, 1, 2)
    p_ref = np.exp(pt.normalize_log(logp, alive))
    p_ref = np.where(np.isnan(p_ref), 0.0, p_ref)
    xf, Pf = pt.fuse_estimate(p_ref, x, P)
    p, u_f, x_f, P_f = pt.fuse_floats(logp.tolist(), alive.tolist(), u.tolist(), x.tolist(),
                                      P.tolist())
    np.testing.assert_allclose(p, p_ref, rtol=1e-12, atol=1e-15)
    if np.any(alive & np.isfinite(logp)):
        scale = max(1.0, np.abs(u).max())
        assert math.isclose(u_f, float(pt.fuse_control(p_ref, u)), rel_tol=1e-12,
                            abs_tol=1e-12 * scale)
        np.testing.assert_allclose(x_f, xf, rtol=1e-12, atol=1e-12 * np.abs(x).max())
        np.testing.assert_allclose(P_f, 0.5 * (Pf + Pf.T), rtol=1e-12,
                                   atol=1e-12 * np.abs(P).max())
