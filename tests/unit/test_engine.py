"""The in-process engine (pac.engine.simulate) against a plain reference loop, its noise, the
paper's claims, and the output contract of docs/architecture.md §6.

References:
(a) ``reference_run`` below: one Monte Carlo run, one hypothesis at a time, in plain Python and
    small numpy matrices, written from docs/architecture.md §3–§4 and the paper §II–§III alone —
    ZOH by
    scipy.linalg.expm of the block matrix, a textbook Kalman filter per filter with its own
    P recursion (standard form (I − KH)P⁻), a textbook backward Riccati, Bayes in log space
    with the floor, and the known_J filter that knows J(t), all fed by loops.draw_noise.
    With the scenario's actuator limit u_max it applies min(max(u, −u_max), u_max) to the
    control of the loop (plant, filters' next prediction and cost) and to u_desired.
(c) the paper's §IV claims as quantified in docs/architecture.md §5 (Simulation I: mean posterior
of J0
    ≥ 0.9 within 10 s over 100 runs; Simulation II: of 4·J0 within 15 s after the change) and
    the paper's "the adaptive signal exactly follows the desired trajectory" (Fig. 2, 8).
(d) the key/shape table of docs/architecture.md §6.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from pac.core import model
from pac.engine import outputs
from pac.engine.loops import command_reference, draw_noise, lq_cost
from pac.engine.simulate import simulate

# ---------------------------------------------------------------- the reference loop


def ref_zoh(J: float, C: float, T: float, gain: float, dt: float):
    """Paper §II: A = [[0,1,0],[0,0,1],[0,−M,−N]], B = [0,0,K]; ZOH via expm([[A, B],[0, 0]]dt)."""
    K, M, N = gain / (T * J), C / (T * J), (T * C + J) / (T * J)
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -M, -N]])
    B = np.array([0.0, 0.0, K])
    block = np.zeros((4, 4))
    block[:3, :3], block[:3, 3] = A * dt, B * dt
    E = expm(block)
    return E[:3, :3], E[:3, 3]


def ref_riccati(models, Wx, wu, Wf):
    """Textbook backward Riccati, L(k) = (wu + GᵀS G)⁻¹ GᵀS Φ over the per-tick models."""
    L = [None] * len(models)
    S = Wf.copy()
    for k in range(len(models) - 1, -1, -1):
        Phi, G = models[k]
        B = G[:, None]
        m = wu + (B.T @ S @ B)[0, 0]
        L[k] = (B.T @ S @ Phi)[0] / m
        S = Wx + Phi.T @ S @ Phi - (Phi.T @ S @ B) @ (B.T @ S @ Phi) / m
    return L


def reference_run(sc, x0, w, v, controller="adaptive"):
    """One run of docs/architecture.md §4 with ``controller`` in the loop ("adaptive", "known_J",
    "nominal_J0").

    Returns per-tick lists: z, u (applied), u_desired (desired filter's control), x_hat (fused),
    posterior, x_true, the terminal state x_final = x(S) and the realized eq. (4) cost."""

    def clip(u):
        return u if sc.u_max is None else min(max(u, -sc.u_max), sc.u_max)

    steps, dt = sc.steps, sc.dt
    H = len(sc.hypotheses)
    # truth and command, per tick, from the scenario's segments (ticks counted in integers)
    J_true, C_true = [], []
    for k in range(steps):
        seg = [s for s in sc.truth if round(s.t_start / dt) <= k][-1]
        J_true.append(seg.J)
        C_true.append(seg.C)
    psi = [0.0] * steps
    for t0, value in sc.command:
        for k in range(round(t0 / dt), steps):
            psi[k] = value
    cache = {}

    def model_of(J, C):
        if (J, C) not in cache:
            cache[(J, C)] = ref_zoh(J, C, sc.T, sc.gain, dt)
        return cache[(J, C)]

    # filters: the H hypotheses, then known_J (knows J(t)), then nominal_J0 (J0)
    models = [[model_of(h.J, h.C)] * steps for h in sc.hypotheses]
    models.append([model_of(J_true[k], C_true[k]) for k in range(steps)])
    models.append([model_of(sc.J_nominal, sc.C)] * steps)
    Wx, Wf = sc.state_weight * np.eye(3), sc.terminal_weight * np.eye(3)
    gains = [ref_riccati(m, Wx, sc.control_weight, Wf) for m in models]
    Qd = np.zeros((3, 3))
    Qd[2, 2] = sc.Q
    R = sc.R
    x_f = [np.array(sc.x0_hat, dtype=float) for _ in models]
    P_f = [np.array(sc.P0, dtype=float) for _ in models]
    logp = [-math.log(H)] * H
    x = np.array(x0, dtype=float)
    u_prev = 0.0
    out = {key: [] for key in ("z", "u", "u_desired", "x_hat", "posterior", "x_true")}
    cost = 0.0
    for k in range(steps):
        x_ref = np.array([psi[k], 0.0, 0.0])
        z = x[0] + v[k]
        ll, u_f = [], []
        for f in range(len(models)):
            if k > 0:
                Phi, G = models[f][k - 1]
                xp = Phi @ x_f[f] + G * u_prev
                Pp = Phi @ P_f[f] @ Phi.T + Qd
            else:
                xp, Pp = x_f[f], P_f[f]
            S = Pp[0, 0] + R
            K = Pp[:, 0] / S
            nu = z - xp[0]
            x_f[f] = xp + K * nu
            P_f[f] = (np.eye(3) - np.outer(K, [1.0, 0.0, 0.0])) @ Pp
            ll.append(-0.5 * (math.log(2 * math.pi * S) + nu * nu / S))
            u_f.append(-float(gains[f][k] @ (x_f[f] - x_ref)))
        # Bayes (eq. 6) in log space, then the floor
        a = [logp[i] + ll[i] for i in range(H)]
        peak = max(a)
        lse = peak + math.log(sum(math.exp(ai - peak) for ai in a))
        logp = [ai - lse for ai in a]
        if sc.floor > 0:
            p = [max(math.exp(lp), sc.floor) for lp in logp]
            total = sum(p)
            logp = [math.log(pi / total) for pi in p]
        p = [math.exp(lp) for lp in logp]
        u_adaptive = sum(p[i] * u_f[i] for i in range(H))
        u = clip({"adaptive": u_adaptive, "known_J": u_f[H], "nominal_J0": u_f[H + 1]}[controller])
        out["z"].append(z)
        out["u"].append(u)
        out["u_desired"].append(clip(u_f[H]))
        out["x_hat"].append(sum(p[i] * x_f[i] for i in range(H)))
        out["posterior"].append(p)
        out["x_true"].append(x.copy())
        e = x - x_ref
        cost += sc.state_weight * float(e @ e) + sc.control_weight * u * u
        Phi_t, G_t = model_of(J_true[k], C_true[k])
        x = Phi_t @ x + G_t * u + w[k]
        u_prev = u
    e = x - np.array([psi[-1], 0.0, 0.0])
    out["cost"] = cost + sc.terminal_weight * float(e @ e)
    out["x_final"] = x
    return out


@pytest.fixture(scope="module")
def short_sim2():
    from pac.core import scenario

    return scenario.load("sim2").with_duration(40.0)  # the change at 30 s is included


@pytest.fixture(scope="module")
def engine_and_reference(short_sim2):
    sc, mc, seed = short_sim2, 3, 11
    sim = simulate(sc, mc=mc, seed=seed, compare=True)
    noise = draw_noise(sc, seed, mc)
    refs = {
        ctrl: [reference_run(sc, noise.x0[m], noise.w[m], noise.v[m, :, 0], ctrl)
               for m in range(mc)]
        for ctrl in ("adaptive", "known_J", "nominal_J0")
    }
    return sc, sim, refs


@pytest.mark.slow  # the reference loops: 2.3 s of CPU; in `make test`
@pytest.mark.parametrize("key", ["z", "u", "u_desired", "x_hat", "posterior", "x_true"])
def test_engine_equals_reference_loop(engine_and_reference, key):
    """Vectorized engine vs the per-run, per-hypothesis reference loop, 3 runs of sim2 over
    40 s (J changes to 4·J0 at 30 s), to 1e-12."""
    _, sim, refs = engine_and_reference
    ref = np.array([r[key] for r in refs["adaptive"]])
    got = sim[key]
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # the reference loops: 2.3 s of CPU; in `make test`
def test_engine_reference_is_not_trivial(engine_and_reference):
    """Guard on the comparison above: the runs move, identify, and re-identify after 30 s."""
    _, sim, refs = engine_and_reference
    post = np.array([r["posterior"] for r in refs["adaptive"]])
    assert np.all(post[:, 250, 0] > 0.9)  # J0 identified before the change
    assert np.all(post[:, -1, 3] > 0.9)  # 4·J0 after it
    assert np.ptp(sim["u"]) > 5.0
    assert np.max(np.abs(sim["u"] - sim["u_desired"])) > 1e-3  # they do differ at times


@pytest.mark.slow  # the reference loops: 2.3 s of CPU; in `make test`
def test_engine_costs_equal_reference_loop(engine_and_reference):
    """Eq. (4) cost of the three closed loops (adaptive, known_J, nominal_J0) on the same noise:
    the summary's mean cost equals the reference loops' mean."""
    _, sim, refs = engine_and_reference
    for ctrl in ("adaptive", "known_J", "nominal_J0"):
        ref_mean = np.mean([r["cost"] for r in refs[ctrl]])
        assert sim.summary["cost"][ctrl]["mean"] == pytest.approx(ref_mean, rel=1e-11)


def test_compare_loops_do_not_change_the_adaptive_runs(short_sim2):
    a = simulate(short_sim2, mc=2, seed=3, compare=True)
    b = simulate(short_sim2, mc=2, seed=3, compare=False)
    for key in ("u", "u_desired", "x_hat", "posterior", "x_true", "z"):
        np.testing.assert_array_equal(a[key], b[key])
    assert "cost" not in b.summary or "known_J" not in b.summary["cost"]


# ---------------------------------------------------------------- actuator limit

U_MAX = 2.0  # [V]; sim1's unlimited control reaches ≈ 14 V on a 10° step


@pytest.fixture(scope="module")
def saturated_and_reference(sim1):
    sc, mc, seed = replace(sim1.with_duration(30.0), u_max=U_MAX), 3, 11
    sim = simulate(sc, mc=mc, seed=seed, compare=True)
    noise = draw_noise(sc, seed, mc)
    refs = {
        ctrl: [reference_run(sc, noise.x0[m], noise.w[m], noise.v[m, :, 0], ctrl)
               for m in range(mc)]
        for ctrl in ("adaptive", "known_J", "nominal_J0")
    }
    return sc, sim, refs


@pytest.mark.slow  # the reference loops: 1.4 s of CPU; in `make test`
@pytest.mark.parametrize("key", ["z", "u", "u_desired", "x_hat", "posterior", "x_true"])
def test_saturated_engine_equals_reference_loop(saturated_and_reference, key):
    """u_max = 2 V on sim1 (30 s, 3 runs): the engine equals the reference loop that clips the
    applied control, to 1e-12."""
    _, sim, refs = saturated_and_reference
    ref = np.array([r[key] for r in refs["adaptive"]])
    np.testing.assert_allclose(sim[key], ref, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # the reference loops: 1.4 s of CPU; in `make test`
def test_saturated_control_stays_within_the_limit(saturated_and_reference):
    """|u| ≤ u_max in every applied control (adaptive and, from the reference loops, known_J
    and nominal_J0), and the limit is active: about 11 % of the adaptive ticks sit on it
    (measured 0.107 over these 3 runs, 0.111 over 20; asserted > 5 %)."""
    _, sim, refs = saturated_and_reference
    assert np.abs(sim["u"]).max() <= U_MAX
    assert np.abs(sim["u_desired"]).max() <= U_MAX
    for ctrl in ("known_J", "nominal_J0"):
        assert max(abs(u) for r in refs[ctrl] for u in r["u"]) <= U_MAX
    assert np.mean(np.abs(sim["u"]) == U_MAX) > 0.05


@pytest.mark.slow  # the reference loops: 1.4 s of CPU; in `make test`
def test_saturated_costs_equal_reference_loop_and_use_the_clipped_u(saturated_and_reference):
    """Eq. (4) cost of the three saturated loops equals the reference loops' (rel 1e-11), and
    it is the cost of the clipped u: lq_cost on the engine's applied trajectory gives it."""
    sc, sim, refs = saturated_and_reference
    for ctrl in ("adaptive", "known_J", "nominal_J0"):
        ref_mean = np.mean([r["cost"] for r in refs[ctrl]])
        assert sim.summary["cost"][ctrl]["mean"] == pytest.approx(ref_mean, rel=1e-11)
    x = np.array([np.vstack([r["x_true"], r["x_final"]]) for r in refs["adaptive"]])
    u = np.array([r["u"] for r in refs["adaptive"]])
    cost = lq_cost(sc, x, u, command_reference(sc))
    np.testing.assert_allclose(cost, [r["cost"] for r in refs["adaptive"]], rtol=1e-12)
    assert sim.summary["cost"]["adaptive"]["mean"] == pytest.approx(cost.mean(), rel=1e-12)


def test_saturate_is_a_clip_and_a_no_op_without_limit():
    u = np.array([-3.0, -2.0, -0.5, 0.0, 1.9, 2.0, 7.0])
    np.testing.assert_array_equal(model.saturate(u, 2.0), [-2.0, -2.0, -0.5, 0.0, 1.9, 2.0, 2.0])
    assert model.saturate(u, None) is u
    assert float(model.saturate(-9.0, 2.5)) == -2.5
    out = np.empty_like(u)
    assert model.saturate(u, 2.0, out=out) is out
    np.testing.assert_array_equal(out, model.saturate(u, 2.0))
    assert model.saturate(u, None, out=out) is out
    np.testing.assert_array_equal(out, u)


# ---------------------------------------------------------------- noise


def test_draw_noise_run_independent_of_run_count(sim1):
    """Run m of seed s draws the same numbers whether 1 or 5 runs are drawn (the distributed
    plant replays run 0 of `pac simulate`)."""
    sc = sim1.with_duration(5.0)
    five = draw_noise(sc, 7, 5)
    one = draw_noise(sc, 7, 1)
    np.testing.assert_array_equal(one.x0[0], five.x0[0])
    np.testing.assert_array_equal(one.w[0], five.w[0])
    np.testing.assert_array_equal(one.v[0], five.v[0])
    for m in range(5):
        single = draw_noise(sc, 7, range(m, m + 1))
        np.testing.assert_array_equal(single.x0[0], five.x0[m])
        np.testing.assert_array_equal(single.w[0], five.w[m])
        np.testing.assert_array_equal(single.v[0], five.v[m])
    # runs and seeds differ
    assert not np.allclose(five.v[0], five.v[1])
    assert not np.allclose(draw_noise(sc, 8, 1).v[0], one.v[0])


def test_simulate_run_independent_of_run_count(sim1):
    sc = sim1.with_duration(5.0)
    one = simulate(sc, mc=1, seed=4)
    five = simulate(sc, mc=5, seed=4)
    for key in ("u", "u_desired", "x_hat", "posterior", "x_true", "z"):
        np.testing.assert_array_equal(one[key][0], five[key][0])


def test_noise_statistics(sim1):
    """w enters the acceleration channel only with variance Q, v has variance R, and
    x(0) ~ N(x̂0, P0) (docs/architecture.md §3). 4000 runs × 50 ticks: sample variances within 5
    %."""
    sc = sim1.with_duration(5.0)
    noise = draw_noise(sc, 0, 4000)
    np.testing.assert_array_equal(noise.w[..., :2], 0.0)
    assert np.var(noise.w[..., 2]) == pytest.approx(sc.Q, rel=0.05)
    assert np.var(noise.v) == pytest.approx(sc.R, rel=0.05)
    cov = np.cov(noise.x0.T)
    np.testing.assert_allclose(np.diag(cov), np.diag(np.array(sc.P0)), rtol=0.1)
    np.testing.assert_allclose(noise.x0.mean(axis=0), sc.x0_hat, atol=0.05)


# ---------------------------------------------------------------- the paper's claims


def first_time(mask: np.ndarray, dt: float) -> float | None:
    idx = np.flatnonzero(mask)
    return None if idx.size == 0 else float(idx[0] * dt)


def identified_control_ratio(sim, k0: int, k1: int, i_true: int) -> tuple[float, float]:
    """rms(u − u_desired)/rms(u_desired) over the identified stretch [k0 + k_0.9, k1) of a
    segment, and the absolute rms error there."""
    mean_post = sim["posterior"].mean(axis=0)[k0:k1, i_true]
    k09 = int(np.flatnonzero(mean_post >= 0.9)[0])
    u = sim["u"][:, k0 + k09 : k1]
    ud = sim["u_desired"][:, k0 + k09 : k1]
    err = float(np.sqrt(np.mean((u - ud) ** 2)))
    return err / float(np.sqrt(np.mean(ud**2))), err


@pytest.fixture(scope="module")
def sim1_100():
    from pac.core import scenario

    sc = scenario.load("sim1")
    return sc, simulate(sc, mc=100, seed=0)


@pytest.fixture(scope="module")
def sim2_100():
    from pac.core import scenario

    sc = scenario.load("sim2")
    return sc, simulate(sc, mc=100, seed=0)


@pytest.mark.slow
def test_simulation_1_identifies_J0_within_10_s(sim1_100):
    """Paper Simulation I (docs/architecture.md §5): the mean posterior of J0 over 100 runs reaches
    0.9
    within 10 s, and stays identified."""
    sc, sim = sim1_100
    seg = sim.summary["segments"][0]
    assert seg["true_index"] == 0 and seg["J_true"] == 2560.0
    mean_p = sim["posterior"].mean(axis=0)[:, 0]
    t09 = first_time(mean_p >= 0.9, sc.dt)
    others = np.delete(sim["posterior"].mean(axis=0), 0, axis=1).max(axis=1)
    t_large = first_time(mean_p > others, sc.dt)
    print(f"\nsim1: time to largest {t_large} s, to 0.9 {t09} s; "
          f"min mean posterior after: {mean_p[round(t09 / sc.dt):].min():.4f}")
    assert seg["time_to_p90_s"] == pytest.approx(t09, abs=1e-9)
    assert seg["time_to_largest_s"] == pytest.approx(t_large, abs=1e-9)
    assert t09 <= 10.0
    assert t_large <= t09
    assert mean_p[round(10.0 / sc.dt):].min() >= 0.9


@pytest.mark.slow
def test_simulation_2_follows_change_within_15_s(sim2_100):
    """Paper Simulation II (docs/architecture.md §5): after J → 4·J0 at 30 s the mean posterior of
    4·J0
    reaches 0.9 within 15 s."""
    sc, sim = sim2_100
    seg0, seg1 = sim.summary["segments"]
    assert (seg1["t_start_s"], seg1["J_true"], seg1["true_index"]) == (30.0, 4 * 2560.0, 3)
    k0 = 300
    mean_post = sim["posterior"].mean(axis=0)
    t09 = first_time(mean_post[k0:, 3] >= 0.9, sc.dt)
    t_large = first_time(mean_post[k0:, 3] > mean_post[k0:, :3].max(axis=1), sc.dt)
    t09_before = first_time(mean_post[:k0, 0] >= 0.9, sc.dt)
    print(f"\nsim2: before the change J0 to 0.9 after {t09_before} s; after the change 4J0 "
          f"largest after {t_large} s, to 0.9 after {t09} s; mean posterior of 4J0 at the "
          f"end {mean_post[-1, 3]:.4f}")
    assert seg1["time_to_p90_s"] == pytest.approx(t09, abs=1e-9)
    assert seg1["time_to_largest_s"] == pytest.approx(t_large, abs=1e-9)
    assert seg0["time_to_p90_s"] == pytest.approx(t09_before, abs=1e-9)
    assert t09 <= 15.0
    assert mean_post[k0 + round(15.0 / sc.dt):, 3].min() >= 0.9
    # Right before the change J0 is held, so the bank really had to switch.
    assert mean_post[k0 - 1, 0] >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("which", ["sim1", "sim2"])
def test_adaptive_control_converges_to_desired(which, sim1_100, sim2_100):
    """Paper Figs. 2, 8: once identified, the adaptive control follows the desired control.

    Measured (seed 0, 100 runs), rms(u − u_desired)/rms(u_desired) over the identified stretch
    (mean posterior of the truth ≥ 0.9 to the end of the segment): sim1 0.080; sim2 0.101
    before the change (it includes the ticks just before 30 s, where the desired controller's
    finite-horizon gain already anticipates 4·J0) and 0.044 after it. Asserted < 0.15. Before
    identification the same ratio is several times larger (the paper's "initial offset"):
    asserted ≥ 3× the identified ratio."""
    sc, sim = sim1_100 if which == "sim1" else sim2_100
    bounds = [sc.tick_of(s.t_start) for s in sc.truth] + [sc.steps]
    errors = []
    for j, seg in enumerate(sim.summary["segments"]):
        k0, k1 = bounds[j], bounds[j + 1]
        ratio, err = identified_control_ratio(sim, k0, k1, seg["true_index"])
        k09 = k0 + round(seg["time_to_p90_s"] / sc.dt)
        u, ud = sim["u"][:, k0:k09], sim["u_desired"][:, k0:k09]
        ratio_before = float(np.sqrt(np.mean((u - ud) ** 2)) / np.sqrt(np.mean(ud**2)))
        print(f"\n{which} segment from {seg['t_start_s']} s: identified stretch "
              f"rms(u - u_desired) = {err:.4f}, relative to rms(u_desired): {ratio:.4f}; "
              f"before identification: {ratio_before:.4f}")
        assert seg["control_rms_error_vs_known_J_after_p90_V"] == pytest.approx(err, rel=1e-9)
        assert ratio < 0.15
        assert ratio_before > 3 * ratio
        errors.append(err)
    whole = np.sqrt(np.mean((sim["u"] - sim["u_desired"]) ** 2))
    assert sim.summary["control_rms_error_vs_known_J_V"] == pytest.approx(whole, rel=1e-12)
    assert whole > max(errors)


@pytest.mark.slow
def test_costs_adaptive_near_known_J_nominal_J0_much_worse(sim1_100, sim2_100):
    """Eq. (4) cost over 100 runs. Measured (seed 0): adaptive/known_J ≈ 1.006 (sim1) and
    1.014 (sim2); nominal_J0/known_J = 1 in sim1 (the nominal design is the truth there) and
    ≈ 2.27 in sim2. Asserted: adaptive within 5 % of known_J; nominal_J0 ≥ 1.5× known_J in
    sim2."""
    c1 = sim1_100[1].summary["cost"]
    c2 = sim2_100[1].summary["cost"]
    print(f"\ncost ratios: sim1 adaptive/known_J {c1['adaptive_over_known_J']:.4f}, "
          f"nominal_J0/known_J {c1['nominal_J0_over_known_J']:.4f}; sim2 adaptive/known_J "
          f"{c2['adaptive_over_known_J']:.4f}, "
          f"nominal_J0/known_J {c2['nominal_J0_over_known_J']:.4f}")
    for c in (c1, c2):
        assert c["adaptive_over_known_J"] == pytest.approx(
            c["adaptive"]["mean"] / c["known_J"]["mean"], rel=1e-12)
        assert 1.0 <= c["adaptive_over_known_J"] < 1.05
    assert c1["nominal_J0_over_known_J"] == pytest.approx(1.0, abs=1e-12)
    assert c2["nominal_J0_over_known_J"] > 1.5


@pytest.mark.slow
def test_adaptive_cost_recomputed_from_arrays(sim2_100):
    """The summary's adaptive cost equals eq. (4) recomputed from runs.npz arrays; the terminal
    state x(S) is rebuilt from x(S−1), u(S−1) and the last plant noise draw."""
    sc, sim = sim2_100
    noise = draw_noise(sc, 0, 100)
    x, u, psi = sim["x_true"], sim["u"], sim["psi_cmd"]
    Phi, G = ref_zoh(4 * 2560.0, 150.0, sc.T, sc.gain, sc.dt)
    x_end = x[:, -1] @ Phi.T + u[:, -1:] * G + noise.w[:, -1]
    e = x.copy()
    e[..., 0] -= psi
    e_end = x_end - np.array([psi[-1], 0.0, 0.0])
    cost = np.sum(e**2, axis=(1, 2)) + np.sum(u**2, axis=1) + 50.0 * np.sum(e_end**2, axis=1)
    assert sim.summary["cost"]["adaptive"]["mean"] == pytest.approx(cost.mean(), rel=1e-10)


# ---------------------------------------------------------------- the output contract


@pytest.fixture(scope="module")
def written_run(tmp_path_factory, short_sim2):
    out = tmp_path_factory.mktemp("run")
    sim = simulate(short_sim2, mc=3, seed=5)
    outputs.write(out, sim.arrays, sim.summary)
    return short_sim2, out


def test_summary_json_contract(written_run):
    _, out = written_run

    def no_nan(name):
        raise AssertionError(f"summary.json holds a non-JSON constant {name}")

    summary = json.loads((out / "summary.json").read_text(), parse_constant=no_nan)
    for key in ("scenario", "engine", "mc", "steps", "dt_s", "seed", "wall_s", "hypotheses",
                "segments", "heading_estimate_mse_deg2", "control_rms_error_vs_known_J_V"):
        assert key in summary, key
    assert summary["scenario"] == "sim2" and summary["engine"] == "inprocess"
    assert (summary["mc"], summary["steps"], summary["dt_s"], summary["seed"]) == (3, 400, 0.1, 5)
    assert isinstance(summary["wall_s"], float) and summary["wall_s"] >= 0
    assert [h["id"] for h in summary["hypotheses"]] == ["j1", "j2", "j3", "j4"]
    assert all(isinstance(h["J"], float) for h in summary["hypotheses"])
    assert [h["J"] for h in summary["hypotheses"]] == [2560.0, 5120.0, 7680.0, 10240.0]
    assert len(summary["segments"]) == 2
    for seg, (t0, J, i) in zip(summary["segments"], [(0.0, 2560.0, 0), (30.0, 10240.0, 3)],
                               strict=True):
        assert (seg["t_start_s"], seg["J_true"], seg["true_index"]) == (t0, J, i)
        assert isinstance(seg["true_index"], int)
        for key in ("time_to_largest_s", "time_to_p90_s"):
            assert key in seg
            assert seg[key] is None or isinstance(seg[key], float)
    assert isinstance(summary["heading_estimate_mse_deg2"], float)
    assert isinstance(summary["control_rms_error_vs_known_J_V"], float)


def test_runs_npz_contract(written_run):
    sc, out = written_run
    M, S, H = 3, 400, 4
    shapes = {
        "t": (S,), "z": (M, S), "u": (M, S), "u_desired": (M, S), "x_true": (M, S, 3),
        "x_hat": (M, S, 3), "posterior": (M, S, H), "J_true": (S,), "psi_cmd": (S,),
        "Phi": (H, 3, 3), "G": (H, 3), "Qd": (3, 3), "R": (), "Hm": (3,), "x0_hat": (3,),
        "P0": (3, 3), "floor": (), "gains": (H, S, 3),
    }
    with np.load(out / "runs.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for key, shape in shapes.items():
        assert key in arrays, key
        assert arrays[key].shape == shape, (key, arrays[key].shape)
        assert arrays[key].dtype == np.float64, (key, arrays[key].dtype)
        assert np.all(np.isfinite(arrays[key])), key
    np.testing.assert_allclose(arrays["posterior"].sum(axis=-1), 1.0, rtol=1e-12)
    assert np.all(arrays["posterior"] >= 0)
    np.testing.assert_allclose(arrays["t"], np.arange(S) * 0.1, rtol=1e-12)
    np.testing.assert_array_equal(arrays["J_true"][:300], 2560.0)
    np.testing.assert_array_equal(arrays["J_true"][300:], 10240.0)
    np.testing.assert_array_equal(arrays["Hm"], [1.0, 0.0, 0.0])
    assert float(arrays["floor"]) == 1e-3 and float(arrays["R"]) == 0.1
    for h, factor in enumerate((1, 2, 3, 4)):
        Phi, G = ref_zoh(2560.0 * factor, 150.0, sc.T, sc.gain, sc.dt)
        np.testing.assert_allclose(arrays["Phi"][h], Phi, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(arrays["G"][h], G, rtol=1e-12, atol=1e-15)
    # round trip through outputs.read
    back, summary = outputs.read(out)
    assert set(back) == set(arrays) and summary["engine"] == "inprocess"


def test_summary_statistics_recomputed_from_npz(written_run):
    """heading_estimate_mse_deg2 is eq. (10) on the heading averaged over ticks;
    control_rms_error_vs_known_J_V is rms(u − u_desired) over runs and ticks."""
    _, out = written_run
    arrays, summary = outputs.read(out)
    mse_k = np.mean((arrays["x_true"][..., 0] - arrays["x_hat"][..., 0]) ** 2, axis=0)
    assert summary["heading_estimate_mse_deg2"] == pytest.approx(mse_k.mean(), rel=1e-12)
    rms = np.sqrt(np.mean((arrays["u"] - arrays["u_desired"]) ** 2))
    assert summary["control_rms_error_vs_known_J_V"] == pytest.approx(rms, rel=1e-12)


def test_runs_npz_is_self_describing(written_run):
    """Anyone can re-verify the posterior, the fused estimate and the applied control from
    runs.npz alone: run each hypothesis' filter (Phi, G, Qd, R, Hm, x0_hat, P0) on z and the
    applied u, Bayes with the floor, and u = Σ p_i · (−gains_i (x̂_i − x_ref))."""
    _, out = written_run
    a, _ = outputs.read(out)
    M, S = a["z"].shape
    H = a["Phi"].shape[0]
    Hm, R, floor = a["Hm"], float(a["R"]), float(a["floor"])
    for m in range(M):
        x = [a["x0_hat"].copy() for _ in range(H)]
        P = [a["P0"].copy() for _ in range(H)]
        logp = np.full(H, -np.log(H))
        for k in range(S):
            ll, u_i = np.empty(H), np.empty(H)
            x_ref = np.array([a["psi_cmd"][k], 0.0, 0.0])
            for i in range(H):
                if k > 0:
                    x[i] = a["Phi"][i] @ x[i] + a["G"][i] * a["u"][m, k - 1]
                    P[i] = a["Phi"][i] @ P[i] @ a["Phi"][i].T + a["Qd"]
                s = Hm @ P[i] @ Hm + R
                K = P[i] @ Hm / s
                nu = a["z"][m, k] - Hm @ x[i]
                x[i] = x[i] + K * nu
                P[i] = (np.eye(3) - np.outer(K, Hm)) @ P[i]
                ll[i] = -0.5 * (np.log(2 * np.pi * s) + nu**2 / s)
                u_i[i] = -a["gains"][i, k] @ (x[i] - x_ref)
            lw = logp + ll
            p = np.exp(lw - lw.max())
            p = np.maximum(p / p.sum(), floor)
            p = p / p.sum()
            logp = np.log(p)
            np.testing.assert_allclose(a["posterior"][m, k], p, rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(a["x_hat"][m, k], p @ np.array(x), rtol=1e-10,
                                       atol=1e-11)
            assert a["u"][m, k] == pytest.approx(p @ u_i, rel=1e-10, abs=1e-11)
