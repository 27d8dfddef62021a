"""The in-process engine with a moving bank (pac.engine.moving_bank) against a plain loop.

Reference: ``reference_run`` below, one Monte Carlo run at a time and one slot at a time,
written from docs/moving-bank.md's conventions with the online pieces of pac.core: each
slot's filter is :func:`pac.core.kalman.step` on its own (x̂, P), its control
:func:`pac.core.lqg.control` with the θ's LQ gains, Bayes :func:`pac.core.partition.
posterior_update` in the log domain with the floor, the rule :func:`pac.core.moving.decide`
per tick, and a move decided at k applied at k + 1 as a restarted worker's hand-off
(workers/hypothesis.py HypothesisFilter.hand_off): x̂ = the fused x̂(k|k), P = the θ's
offline P_θ(k|k) (:func:`pac.core.bank.build` for that θ), the posterior entering it at the
floor (:func:`pac.core.partition.enter_at_floor`). The known-J filter runs beside it. The
loop is written for any linear model (z = H x + v of p outputs, x_ref the command on the
reference state), so that it checks the DC motor's moving bank (θ = (J, b)) and REMUS's of two
outputs (depth and pitch) as it checks the paper's.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_valid_summary

from pac.core import bank, kalman, lqg, model, moving, partition, scenario
from pac.engine import outputs
from pac.engine.loops import command_reference, draw_noise, lq_cost
from pac.engine.simulate import simulate

KEYS = ("z", "u", "u_desired", "x_hat", "posterior", "x_true", "bank_J", "bank_C")


def reference_run(sc: scenario.Scenario, x0, w, v):
    S, dt, rule = sc.steps, sc.dt, sc.bank
    Qd, Hm, R = (bank.noise_covariance(sc), bank.measurement_matrix(sc),
                 bank.measurement_covariance(sc))
    x_refs = command_reference(sc)
    paper = not math.isnan(sc.J_nominal)  # θ = (J, C): bank_J and bank_C
    offline: dict[tuple[float, ...], bank.FilterBank] = {}

    def theta(th: tuple[float, ...]) -> bank.FilterBank:
        if th not in offline:
            offline[th] = bank.build(sc, np.full((1, S, len(th)), th))
        return offline[th]

    truth = bank.build(sc, sc.true_theta()[None])  # the known-J filter's model and gains
    state = moving.BankState.initial(sc.hypotheses)
    filt = [(np.array(sc.x0_hat, dtype=float), np.array(sc.P0, dtype=float))
            for _ in state.slots]
    des = (np.array(sc.x0_hat, dtype=float), np.array(sc.P0, dtype=float))
    logp = partition.uniform_log_prior(len(state.slots))
    x, u_prev, pending, x_fused = np.array(x0, dtype=float), 0.0, None, None
    out: dict[str, list] = {}
    moves = []
    for k in range(S):
        x_ref = x_refs[k]
        if pending is not None:  # the move of k − 1: hand-off and entry at the floor
            n = pending.index
            filt[n] = (x_fused.copy(), theta(pending.added.theta).P[0, k - 1].copy())
            logp = partition.enter_at_floor(logp, n, sc.floor)
            pending = None
        z = Hm @ x + v[k]
        ll, u_i, x_i = [], [], []
        for n, s in enumerate(state.slots):
            fb = theta(s.theta)
            Phi, G = fb.Phi[0, max(k - 1, 0)], fb.G[0, max(k - 1, 0)]
            xn, Pn, lln = kalman.step(*filt[n], z, u_prev, Phi, G, Qd, Hm, R, first=(k == 0))
            filt[n] = (xn, Pn)
            ll.append(float(lln))
            x_i.append(xn)
            u_i.append(float(lqg.control(xn, fb.lq_gain[0, k], x_ref)))
        xd, Pd, _ = kalman.step(*des, z, u_prev, truth.Phi[0, max(k - 1, 0)],
                                truth.G[0, max(k - 1, 0)], Qd, Hm, R, first=(k == 0))
        des = (xd, Pd)
        u_des = float(model.saturate(lqg.control(xd, truth.lq_gain[0, k], x_ref), sc.u_max))
        logp = partition.posterior_update(logp, np.array(ll), floor=sc.floor)
        p = np.exp(logp)
        x_fused = sum(p[n] * x_i[n] for n in range(len(p)))
        u = float(model.saturate(sum(p[n] * u_i[n] for n in range(len(p))), sc.u_max))
        slots = ((("bank_J", [s.J for s in state.slots]), ("bank_C", [s.C for s in state.slots]))
                 if paper else (("bank_theta", [s.theta for s in state.slots]),))
        z_out = float(z[0]) if len(z) == 1 else z
        for key, val in (("z", z_out), ("u", u), ("u_desired", u_des), ("x_hat", x_fused),
                         ("posterior", p), ("x_true", x.copy()), *slots):
            out.setdefault(key, []).append(val)
        state, move = moving.decide(state, k, p.tolist(), rule, dt)
        if move is not None:
            pending = move
            moves.append(move)
        x = truth.Phi[0, k] @ x + truth.G[0, k] * u + w[k]
        u_prev = u
    return out, moves


@pytest.fixture(scope="module")
def moving_short(tmp_path_factory):
    """25 s: J0 until 8 s, then 6·J0 (beyond the bank J0·{1, 2, 3, 4}); a dwell of 1 s and
    refine, so that each run extends below J0, then up past 4·J0, and refines."""
    from conftest import BASE_SCENARIO, merged, to_toml

    path = tmp_path_factory.mktemp("sc") / "moving.toml"
    path.write_text(to_toml(merged(BASE_SCENARIO, {
        "name": "moving", "duration": 25.0,
        "truth": [{"t_start": 0.0, "J": 2560.0}, {"t_start": 8.0, "J": 6 * 2560.0}],
        "bank": {"moving": True, "dwell": 1.0, "step_J": 1.5, "refine": True,
                 "refine_min_step": 1.1},
    })))
    return scenario.load(path)


def engine_and_reference(sc: scenario.Scenario, mc: int, seed: int):
    """``(sc, the engine's simulation, the reference loop of each run)``, the same draws."""
    sim = simulate(sc, mc=mc, seed=seed, compare=False)
    noise = draw_noise(sc, seed, mc)
    refs = [reference_run(sc, noise.x0[m], noise.w[m], noise.v[m]) for m in range(mc)]
    return sc, sim, refs


@pytest.fixture(scope="module")
def moving_and_reference(moving_short):
    return engine_and_reference(moving_short, mc=3, seed=2)


@pytest.mark.slow  # the reference loop: 1.9 s of CPU; in `make test`
@pytest.mark.parametrize("key", KEYS)
def test_moving_engine_equals_the_reference_loop(moving_and_reference, key):
    """Vectorized moving-bank engine vs the per-run, per-slot loop, 3 runs, to 1e-12."""
    _, sim, refs = moving_and_reference
    ref = np.array([r[key] for r, _ in refs])
    assert sim[key].shape == ref.shape
    np.testing.assert_allclose(sim[key], ref, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # the reference loop: 1.9 s of CPU; in `make test`
def test_moving_engine_moves_as_the_reference_loop(moving_and_reference):
    """The same moves (run, tick, slot, θ in and out, kind), and several of them in every
    run, of both kinds: the comparison above is not of a bank that stood still."""
    sc, sim, refs = moving_and_reference
    got = sorted((m["run"], m["k"], m["index"], m["kind"], m["added"]["id"], m["added"]["J"],
                  m["retired"]["id"]) for m in sim.summary["bank"]["moves"])
    want = sorted((run, mv.k, mv.index, mv.kind, mv.added.id, mv.added.J, mv.retired.id)
                  for run, (_, mvs) in enumerate(refs) for mv in mvs)
    assert got == want
    per_run = [sum(1 for g in got if g[0] == run) for run in range(3)]
    print(f"\nmoves per run {per_run}; kinds {sorted({g[3] for g in got})}")
    assert min(per_run) >= 2
    assert {g[3] for g in got} == {"extend", "refine"}
    assert sim.summary["bank"]["moves_total"] == len(got)
    for m in sim.summary["bank"]["moves"]:
        assert m["t_s"] == pytest.approx(m["k"] * sc.dt)
        # the θ of the slot changes at k + 1, not before
        assert sim["bank_J"][m["run"], m["k"], m["index"]] == m["retired"]["J"]
        assert sim["bank_J"][m["run"], m["k"] + 1, m["index"]] == m["added"]["J"]


def test_a_fixed_bank_is_the_fixed_engine(moving_short):
    """bank.moving = false runs the fixed engine (no bank arrays, no bank section)."""
    fixed_sc = replace(moving_short, bank=replace(moving_short.bank, moving=False))
    sim = simulate(fixed_sc, mc=2, seed=1, compare=False)
    assert "bank_J" not in sim.arrays and "bank" not in sim.summary


def test_moving_summary_compares_with_the_fixed_bank_on_the_same_noise():
    """With compare, the summary's known_J, nominal_J0 and fixed_bank costs are the fixed
    engine's (same seed: the runs share noise), and the windowed costs start at the tick at
    which the mean mass within 15 % of the true J first reaches 0.9 (sim4 over 30 s)."""
    sc = scenario.load("sim4", duration=30.0)
    sim = simulate(sc, mc=3, seed=2, compare=True)
    fixed_sc = replace(sc, bank=replace(sc.bank, moving=False))
    fixed = simulate(fixed_sc, mc=3, seed=2, compare=True)
    cost = sim.summary["cost"]
    assert cost["fixed_bank"] == fixed.summary["cost"]["adaptive"]
    assert cost["known_J"] == fixed.summary["cost"]["known_J"]
    assert cost["nominal_J0"] == fixed.summary["cost"]["nominal_J0"]
    assert cost["fixed_bank_over_known_J"] == pytest.approx(
        cost["fixed_bank"]["mean"] / cost["known_J"]["mean"], rel=1e-12)
    window = sim.summary["bank"]["cost_after_identification"]
    ident = sim.summary["bank"]["identification"][-1]
    assert window["t_from_s"] == pytest.approx(ident["t_start_s"] + ident["time_to_p90_s"])
    assert window["adaptive"]["mean"] < cost["adaptive"]["mean"]
    mass = outputs.mass_within(sim["posterior"], sim["bank_J"], sim["J_true"]).mean(axis=0)
    k_id = round(window["t_from_s"] / sc.dt)
    assert mass[k_id] >= 0.9 and mass[k_id - 1] < 0.9
    x_ref = command_reference(sc)
    assert window["adaptive"]["mean"] == pytest.approx(
        lq_cost(sc, np.concatenate([sim["x_true"], x_end(sc, sim, 2)], axis=1), sim["u"],
                x_ref, start=k_id).mean(), rel=1e-12)
    assert_valid_summary(sim.summary)


def x_end(sc, sim, seed):
    """x(S) of every run from x(S − 1), u(S − 1) and the last plant noise (the truth's model)."""
    noise = draw_noise(sc, seed, sim["u"].shape[0])
    J, C = sc.true_parameters()
    fb = bank.build(sc, np.stack([J, C], axis=-1)[None, -1:])
    x = sim["x_true"][:, -1] @ fb.Phi[0, 0].T + sim["u"][:, -1:] * fb.G[0, 0] + noise.w[:, -1]
    return x[:, None]


# ------------------------------------------------------------ another model: the DC motor

EXAMPLES = Path(__file__).parents[2] / "examples"
#: The DC motor whose true J = 0.07 lies beyond its bank J = {0.005 … 0.04}, its bank moving J
#: by steps of 1.8 (b stays: one value in the bank).
MOTOR_MOVING = EXAMPLES / "dc_motor" / "dc_motor_moving.toml"


def motor_scenario(tmp: Path, bank: str) -> Path:
    """The DC-motor example (its fixed bank) with the ``[bank]`` table ``bank``."""
    shutil.copy(EXAMPLES / "dc_motor" / "dc_motor.py", tmp / "dc_motor.py")
    (tmp / "motor.toml").write_text((EXAMPLES / "dc_motor" / "dc_motor.toml").read_text()
                                    + bank)
    return tmp / "motor.toml"


@pytest.fixture(scope="module")
def motor_and_reference():
    return engine_and_reference(scenario.load(MOTOR_MOVING, duration=3.0), mc=2, seed=4)


@pytest.mark.slow  # the reference loop: 1.0 s of CPU; in `make test`
@pytest.mark.parametrize("key", ["z", "u", "u_desired", "x_hat", "posterior", "x_true",
                                 "bank_theta"])
def test_the_dc_motors_moving_engine_equals_the_reference_loop(motor_and_reference, key):
    """The DC motor's moving bank (θ = (J, b), n = 2) in the vectorized engine vs the per-run,
    per-slot loop, 2 runs, to 1e-12; the bank moves J past its edge toward the truth."""
    _, sim, refs = motor_and_reference
    ref = np.array([r[key] for r, _ in refs])
    assert sim[key].shape == ref.shape
    np.testing.assert_allclose(sim[key], ref, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # the reference loop: 1.0 s of CPU; in `make test`
def test_the_dc_motors_bank_moves_toward_the_truth(motor_and_reference):
    """The same moves as the reference loop, every one an extension in J above the bank's
    edge (b has one value: it stays), θ by name in the summary, and the bank comes to hold a
    slot within 15 % of the true J = 0.07 (none of the first bank does)."""
    sc, sim, refs = motor_and_reference
    got = [(m["run"], m["k"], m["index"], m["added"]["id"], m["added"]["theta"],
            m["retired"]["id"]) for m in sim.summary["bank"]["moves"]]
    want = [(run, mv.k, mv.index, mv.added.id, dict(zip(("J", "b"), mv.added.theta, strict=True)),
             mv.retired.id) for run, (_, mvs) in enumerate(refs) for mv in mvs]
    assert sorted(got) == sorted(want) and got
    assert all(m["kind"] == "extend" and m["added"]["J"] is None
               and m["added"]["theta"]["b"] == 0.1 for m in sim.summary["bank"]["moves"])
    for run in range(2):  # J · 1.8 beyond the edge, then beyond the newcomer
        added = [m["added"]["theta"]["J"] for m in sim.summary["bank"]["moves"]
                 if m["run"] == run]
        assert added == pytest.approx([0.04 * 1.8 ** i for i in range(1, len(added) + 1)])
    ident = sim.summary["bank"]["identification"]
    assert len(ident) == 1 and ident[0]["J_true"] is None
    assert ident[0]["time_to_held_s"] is not None
    assert sim.summary["segments"][0]["theta_true"] == {"J": 0.07, "b": 0.1}
    assert "bank_J" not in sim.arrays and sim["bank_theta"].shape == (2, sc.steps, 4, 2)
    assert_valid_summary(sim.summary)


#: REMUS measuring depth and pitch (p = 2) whose true I_yy = 20.7 lies beyond its bank
#: I_yy = {3.45 … 13.8}; its bank moves I_yy by steps of 1.5 after a dwell of 1 s.
REMUS_TWO_MOVING = ("[bank]\nmoving = true\ndwell = 1.0\n",
                    ("Iyy = 6.9\nzg", "Iyy = 20.7\nzg"))


@pytest.fixture(scope="module")
def remus_two_and_reference(tmp_path_factory):
    text = (Path(scenario.__file__).parent / "scenarios" / "remus-depth-pitch.toml").read_text()
    bank_table, (truth, moved) = REMUS_TWO_MOVING
    assert truth in text
    path = tmp_path_factory.mktemp("remus") / "two.toml"
    path.write_text(text.replace(truth, moved).replace("[command]", bank_table + "\n[command]"))
    return engine_and_reference(scenario.load(path, duration=6.0), mc=2, seed=1)


@pytest.mark.parametrize("key", ["z", "u", "u_desired", "x_hat", "posterior", "x_true",
                                 "bank_theta"])
def test_a_moving_bank_of_two_outputs_equals_the_reference_loop(remus_two_and_reference,
                                                                  key):
    """REMUS's moving bank measuring depth and pitch (p = 2: ν and S (2, 2) per slot, eq. 7
    with ln det S and νᵀS⁻¹ν) in the vectorized engine vs the per-run, per-slot loop, 2 runs,
    to 1e-12, and the bank extends I_yy above its edge toward the truth."""
    _, sim, refs = remus_two_and_reference
    ref = np.array([r[key] for r, _ in refs])
    assert sim[key].shape == ref.shape
    np.testing.assert_allclose(sim[key], ref, rtol=1e-12, atol=1e-12)
    got = [(m["run"], m["k"], m["index"], m["added"]["theta"]["Iyy"])
           for m in sim.summary["bank"]["moves"]]
    want = [(run, mv.k, mv.index, mv.added.theta[0]) for run, (_, mvs) in enumerate(refs)
            for mv in mvs]
    assert sorted(got) == sorted(want)
    assert {run for run, *_ in got} == {0, 1}
    assert all(iyy > 13.8 for *_, iyy in got)


@pytest.mark.parametrize(("bank", "match"), [
    ("[bank]\nmoving = true\nstep = { c = 2.0 }\n",
     r"'bank.step.c' = 2.0: not a parameter of the model \(J, b\)"),
    ("[bank]\nmoving = true\nstep = { J = 1.0 }\n", r"'bank.step.J' = 1.0: must be > 1"),
    ("[bank]\nmoving = true\nmin = { J = 0.01 }\n",
     r"'bank.min.J' = 0.01: above a hypothesis J = 0.005"),
    ("[bank]\nmoving = true\nstep = 1.8\n", r"'bank.step' = 1.8: must be a table"),
    ("[bank]\nmoving = true\nstep_J = 1.8\n", r"step_J"),
], ids=["unknown-parameter", "step-1", "min-above", "not-a-table", "the-papers-field"])
def test_another_models_bad_bank_is_refused(tmp_path, bank, match):
    with pytest.raises(scenario.ScenarioError, match=match):
        scenario.load(motor_scenario(tmp_path, bank))


def test_the_distributed_loop_takes_another_models_moving_bank(tmp_path):
    """A Bank names θ's parameters (docs/protocol.md §6.9): pac run, a launch manifest and a
    fusion replica take another model's moving bank, and its newcomer is started with θ by
    those names."""
    from pac import wire
    from pac.deploy import manifest
    from pac.deploy.run import DistributedRun, RunConfig
    from pac.fusion.core import FusionCore

    path = MOTOR_MOVING
    sc = scenario.load(path)
    bank = FusionCore(sc, "a", "r1").bank_message(0)
    assert [s.theta for s in bank.slots] == [dict(zip(("J", "b"), h.theta, strict=True))
                                             for h in sc.hypotheses]
    run = DistributedRun(RunConfig(scenario=sc, out=tmp_path / "run"))
    spec = run.newcomer_spec(wire.BankSlot(id="m1", theta={"J": 0.04, "b": 0.1}), 17, 3)
    argv = list(spec.argv)
    assert argv[argv.index("--theta") + 1] == "J=0.04,b=0.1"
    assert spec.ident == "m1 J=0.04 b=0.1 k=17"
    hosts = {"plant": {"address": "10.231.0.1", "listen": "tcp/10.231.0.1:7447",
                       "plant": True, "fusion": ["a"], "workers": list(sc.hypothesis_ids)}}
    m = manifest.from_dict({"scenario": {"name": path.name, "run": "t1"}, "hosts": hosts},
                           base_dir=path.parent)
    assert m.loop_scenario.bank.moving


# ---------------------------------------------------------------- the claims (sim3, sim4)


@pytest.fixture(scope="module")
def claims():
    return {name: simulate(name, mc=100, seed=0) for name in ("sim3", "sim4")}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sim3", "sim4"])
def test_the_moving_bank_claims(claims, name):
    """The claims in the header comments of pac/core/scenarios/sim3.toml and sim4.toml
    (docs/moving-bank.md, "Claims"), over 100 runs, seed 0, for the last stretch of constant
    truth (sim3: after the change at 30 s; sim4: from t = 0). Measured: sim3 held 2.3 s,
    mass ≥ 0.9 after 10.8 s, windowed cost / known_J 1.019, fixed bank's 1.091; sim4 held
    4.1 s, 10.7 s, 0.992, 4.27. Asserted: held and mass ≥ 0.9 within 20 s, the windowed
    cost within 5 % of known_J, below the fixed bank's, and the mass stays above 0.8."""
    sim = claims[name]
    bank_summary = sim.summary["bank"]
    last = bank_summary["identification"][-1]
    window = bank_summary["cost_after_identification"]
    print(f"\n{name}: held after {last['time_to_held_s']} s, mass >= 0.9 after "
          f"{last['time_to_p90_s']} s, windowed cost from {window['t_from_s']} s: adaptive/"
          f"known_J {window['adaptive_over_known_J']:.4f}, fixed_bank/known_J "
          f"{window['fixed_bank_over_known_J']:.4f}; whole run {sim.summary['cost']}; "
          f"{bank_summary['moves_total']} moves")
    assert last["t_start_s"] == {"sim3": 30.0, "sim4": 0.0}[name]
    assert last["time_to_held_s"] is not None and last["time_to_held_s"] <= 20.0
    assert last["time_to_p90_s"] is not None and last["time_to_p90_s"] <= 20.0
    assert abs(window["adaptive_over_known_J"] - 1.0) <= 0.05
    assert window["adaptive_over_known_J"] < window["fixed_bank_over_known_J"]
    # recomputed from the arrays: the bank holds the truth in every run, the mass stays up
    sc = scenario.load(name)
    k0 = sc.tick_of(last["t_start_s"])
    near = outputs.within(sim["bank_J"], sim["J_true"])
    k_held = k0 + round(last["time_to_held_s"] / sc.dt)
    assert near[:, k_held].any(axis=-1).all()
    assert k_held == k0 or not near[:, k_held - 1].any(axis=-1).all()
    mass = outputs.mass_within(sim["posterior"], sim["bank_J"], sim["J_true"]).mean(axis=0)
    k_id = k0 + round(last["time_to_p90_s"] / sc.dt)
    assert mass[k_id] >= 0.9 and mass[k_id:].min() > 0.8
