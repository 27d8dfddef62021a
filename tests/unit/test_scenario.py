"""Scenario files (docs/architecture.md §5): the built-ins, user TOML files, and every validation
error.

References: the paper's §IV description of Simulations I and II and the documented choices in
pac/core/scenarios/*.toml (±10° commands every 10 s, J0 = 2560).
"""

from __future__ import annotations

import re
from importlib import resources

import numpy as np
import pytest
from conftest import DELETE

from pac.core import scenario
from pac.core.scenario import ScenarioError
from pac.engine.outputs import true_hypothesis

J0 = 2560.0


def true_index(sc: scenario.Scenario, seg: scenario.Segment) -> int | None:
    """The hypothesis the summary reports as the truth of ``seg``."""
    return true_hypothesis(seg.J, seg.C, [h.J for h in sc.hypotheses],
                           [h.C for h in sc.hypotheses])


# ---------------------------------------------------------------- built-ins


def test_builtin_names():
    assert {"sim1", "sim2"} <= set(scenario.builtin_names())


def test_sim1(sim1):
    """Paper §IV Simulation I: bank J0·{1, 2, 3, 4}, true J = J0 throughout, 60 s at dt 0.1."""
    assert sim1.name == "sim1"
    assert sim1.hypothesis_ids == ["j1", "j2", "j3", "j4"]
    np.testing.assert_allclose([h.J for h in sim1.hypotheses], [J0, 2 * J0, 3 * J0, 4 * J0])
    assert all(h.C == 150.0 for h in sim1.hypotheses)
    assert (sim1.dt, sim1.duration, sim1.steps) == (0.1, 60.0, 600)
    assert (sim1.T, sim1.C, sim1.Q, sim1.R) == (0.3, 150.0, 0.25, 0.1)
    assert sim1.gain / (sim1.T * sim1.J_nominal) == pytest.approx(10.0)  # K = 10 at J0
    assert (sim1.terminal_weight, sim1.state_weight, sim1.control_weight) == (50.0, 1.0, 1.0)
    assert sim1.floor == 1e-3
    J, C = sim1.true_parameters()
    np.testing.assert_array_equal(J, J0)
    np.testing.assert_array_equal(C, 150.0)
    assert sim1.nominal_index == 0
    assert true_index(sim1, sim1.truth[0]) == 0


def test_sim2(sim2):
    """Paper §IV Simulation II: J = J0 before 30 s, 4·J0 from 30 s on; 90 s."""
    assert sim2.hypothesis_ids == ["j1", "j2", "j3", "j4"]
    assert (sim2.duration, sim2.steps) == (90.0, 900)
    J, _ = sim2.true_parameters()
    np.testing.assert_array_equal(J[:300], J0)
    np.testing.assert_array_equal(J[300:], 4 * J0)
    assert [s.t_start for s in sim2.truth] == [0.0, 30.0]
    assert [true_index(sim2, s) for s in sim2.truth] == [0, 3]
    np.testing.assert_array_equal(sim2.t, np.arange(900) * 0.1)


@pytest.mark.parametrize("name", ["sim1", "sim2"])
def test_psi_cmd_square_wave(name):
    """±10° heading commands switching every 10 s, starting at +10° (scenario files)."""
    sc = scenario.load(name)
    psi = sc.psi_cmd()
    k = np.arange(sc.steps)
    expected = np.where((k // 100) % 2 == 0, 10.0, -10.0)
    np.testing.assert_array_equal(psi, expected)


def test_with_duration(sim2):
    short = sim2.with_duration(25.0)
    assert (short.duration, short.steps) == (25.0, 250)
    assert [s.t_start for s in short.truth] == [0.0]  # the change at 30 s drops out
    assert [c[0] for c in short.command] == [0.0, 10.0, 20.0]
    np.testing.assert_array_equal(short.psi_cmd(), sim2.psi_cmd()[:250])
    longer = sim2.with_duration(40.0)
    J, _ = longer.true_parameters()
    np.testing.assert_array_equal(J[300:], 4 * J0)
    assert sim2.duration == 90.0  # frozen: the original is untouched
    with pytest.raises(ScenarioError, match=r"'duration' = -1"):
        sim2.with_duration(-1)


def test_user_file_loads_with_defaults(write_scenario):
    path = write_scenario({"hypotheses": {"J_factors": DELETE, "J": [1000.0, 2000.0]}})
    sc = scenario.load(path)
    assert sc.hypothesis_ids == ["j1", "j2"]
    assert sc.source == str(path)
    assert sc.steps == 200


def test_two_d_grid_over_J_and_C(write_scenario):
    """A 2-D grid gives len(J)·len(C) hypotheses, every pair once."""
    Js, Cs = [2560.0, 5120.0, 7680.0], [100.0, 150.0]
    sc = scenario.load(write_scenario({"hypotheses": {"J_factors": DELETE, "J": Js, "C": Cs}}))
    assert len(sc.hypotheses) == len(Js) * len(Cs)
    assert {(h.J, h.C) for h in sc.hypotheses} == {(j, c) for j in Js for c in Cs}
    assert len(set(sc.hypothesis_ids)) == 6
    # The truth (J0, C = 150) is one of them and true_index finds it.
    i = true_index(sc, sc.truth[0])
    assert i is not None and (sc.hypotheses[i].J, sc.hypotheses[i].C) == (2560.0, 150.0)


def test_command_steps_schedule(write_scenario):
    sc = scenario.load(write_scenario({"command": {
        "amplitude": DELETE, "switch_every": DELETE, "steps": [[5.0, 20.0], [12.5, -5.0]]}}))
    psi = sc.psi_cmd()
    np.testing.assert_array_equal(psi[:50], 0.0)  # before the first step: heading 0
    np.testing.assert_array_equal(psi[50:125], 20.0)
    np.testing.assert_array_equal(psi[125:], -5.0)


def test_limits_default_to_none_and_180(sim1, sim2, write_scenario):
    """The paper has no actuator limit; headings are bounded by ±180° unless a file says so."""
    for sc in (sim1, sim2, scenario.load(write_scenario())):
        assert (sc.u_max, sc.command_limit) == (None, 180.0)


def test_actuator_and_command_limits_load(write_scenario):
    sc = scenario.load(write_scenario({
        "plant": {"u_max": 20.0},
        "command": {"amplitude": DELETE, "switch_every": DELETE, "limit": 30.0,
                    "steps": [[0.0, 30.0], [5.0, -30.0]]}}))
    assert (sc.u_max, sc.command_limit) == (20.0, 30.0)
    assert sc.with_duration(10.0).u_max == 20.0
    np.testing.assert_array_equal(sc.psi_cmd()[[0, 49, 50, -1]], [30.0, 30.0, -30.0, -30.0])
    # the default limit admits ±180° exactly
    edge = scenario.load(write_scenario({"command": {"amplitude": -180.0}}))
    assert edge.command[0] == (0.0, -180.0)


# ---------------------------------------------------------------- validation errors


def raises_naming(*parts: str):
    """pytest.raises(ScenarioError) whose message contains every part, in order."""
    return pytest.raises(ScenarioError, match=".*".join(re.escape(p) for p in parts))


CASES = [
    # (id, overrides, parts the message must contain)
    ("unknown top-level key", {"bogus_key": 1}, ["unknown key 'bogus_key'"]),
    ("unknown key in section", {"plant": {"Jnominal": 3.0}}, ["unknown key 'plant.Jnominal'"]),
    ("unknown key in truth", {"truth": [{"t_start": 0.0, "J": 2560.0, "Jay": 1.0}]},
     ["unknown key 'truth[0].Jay'"]),
    ("missing truth", {"truth": DELETE}, ["missing field 'truth'"]),
    ("missing later t_start", {"truth": [{"t_start": 0.0, "J": 2560.0}, {"J": 5120.0}]},
     ["missing field 'truth[1].t_start'"]),
    ("missing truth J", {"truth": [{"t_start": 0.0}]}, ["missing field 'truth[0].J'"]),
    ("missing hypotheses", {"hypotheses": {"J_factors": DELETE}},
     ["missing field 'hypotheses.J'"]),
    ("zero dt", {"dt": 0.0}, ["'dt'", "0.0", "> 0"]),
    ("negative dt", {"dt": -0.1}, ["'dt'", "-0.1", "> 0"]),
    ("string dt", {"dt": "fast"}, ["'dt'", "'fast'", "finite number"]),
    ("nan dt", {"dt": float("nan")}, ["'dt'", "nan", "finite number"]),
    ("duration < dt", {"duration": 0.05}, ["'duration'", "0.05"]),
    ("non-positive J", {"hypotheses": {"J_factors": DELETE, "J": [2560.0, -5.0]}},
     ["'hypotheses.J[1]'", "-5.0", "> 0"]),
    ("zero J", {"hypotheses": {"J_factors": DELETE, "J": [0.0, 2560.0]}},
     ["'hypotheses.J[0]'", "0.0", "> 0"]),
    ("non-positive C grid", {"hypotheses": {"C": [150.0, 0.0]}},
     ["'hypotheses.C[1]'", "0.0", "> 0"]),
    ("non-positive truth J", {"truth": [{"t_start": 0.0, "J": -2560.0}]},
     ["'truth[0].J'", "-2560.0", "> 0"]),
    ("non-positive plant T", {"plant": {"T": -0.3}}, ["'plant.T'", "-0.3", "> 0"]),
    ("negative Q", {"noise": {"Q": -1.0}}, ["'noise.Q'", "-1.0", ">= 0"]),
    ("zero R", {"noise": {"R": 0.0}}, ["'noise.R'", "0.0", ">= 1e-09"]),
    ("P0 not PSD", {"initial": {"P0": [[1.0, 0.0, 0.0], [0.0, -0.1, 0.0], [0.0, 0.0, 1.0]]}},
     ["'initial.P0'", "-0.1", "positive semi-definite"]),
    ("P0 not symmetric",
     {"initial": {"P0": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}},
     ["'initial.P0'", "0.5", "symmetric"]),
    ("P0 wrong shape", {"initial": {"P0": [[1.0, 0.0], [0.0, 1.0]]}},
     ["'initial.P0'", "[[1.0, 0.0], [0.0, 1.0]]", "3x3"]),
    ("x0_hat wrong length", {"initial": {"x0_hat": [0.0, 0.0]}},
     ["'initial.x0_hat'", "[0.0, 0.0]", "3 entries"]),
    ("empty hypotheses", {"hypotheses": {"J_factors": DELETE, "J": []}},
     ["'hypotheses.J'", "[]", "non-empty"]),
    ("empty J_factors", {"hypotheses": {"J_factors": []}},
     ["'hypotheses.J_factors'", "[]", "non-empty"]),
    ("duplicate hypotheses", {"hypotheses": {"J_factors": DELETE, "J": [2560.0, 5120.0, 2560.0]}},
     ["'hypotheses'", "duplicate", "J=2560.0", "C=150.0"]),
    ("duplicate ids", {"hypotheses": {"ids": ["a", "b", "a", "c"]}},
     ["'hypotheses.ids'", "['a', 'b', 'a', 'c']", "duplicate"]),
    ("ids count", {"hypotheses": {"ids": ["a", "b"]}},
     ["'hypotheses.ids'", "['a', 'b']", "4"]),
    ("ids not names", {"hypotheses": {"ids": ["a", "b c", "d", "e"]}},
     ["'hypotheses.ids[1]'", "'b c'", "must be an id"]),
    ("id too long", {"hypotheses": {"ids": ["a", "b", "c", "d" * 33]}},
     ["'hypotheses.ids[3]'", "'ddd", "1-32"]),
    ("id starting with -", {"hypotheses": {"ids": ["a", "-b", "c", "d"]}},
     ["'hypotheses.ids[1]'", "'-b'", "starting with a letter or digit"]),
    ("J and J_factors", {"hypotheses": {"J": [1.0]}}, ["'hypotheses.J'", "'hypotheses.J_factors'"]),
    ("floor too large", {"posterior": {"floor": 0.3}}, ["'posterior.floor'", "0.3", "1/4"]),
    ("switch probability", {"posterior": {"switch_probability": 1.0}},
     ["'posterior.switch_probability'", "1.0", "< 1"]),
    ("horizon", {"cost": {"horizon": "forever"}}, ["'cost.horizon'", "'forever'"]),
    ("control weight", {"cost": {"control": 0.0}}, ["'cost.control'", "0.0", "> 0"]),
    ("command outside run",
     {"command": {"amplitude": DELETE, "switch_every": DELETE,
                  "steps": [[0.0, 10.0], [25.0, -10.0]]}},
     ["'command.steps[1]'", "[25.0, -10.0]", "outside the run", "20.0"]),
    ("command times decrease",
     {"command": {"amplitude": DELETE, "switch_every": DELETE,
                  "steps": [[0.0, 10.0], [8.0, 5.0], [4.0, -10.0]]}},
     ["'command.steps[2]'", "[4.0, -10.0]", "increase"]),
    ("command step not a pair",
     {"command": {"amplitude": DELETE, "switch_every": DELETE, "steps": [[0.0, 10.0, 3.0]]}},
     ["'command.steps[0]'", "[0.0, 10.0, 3.0]"]),
    ("command steps and amplitude", {"command": {"steps": [[0.0, 10.0]]}},
     ["'command.steps'", "'amplitude'"]),
    ("switch_every", {"command": {"switch_every": 0.0}},
     ["'command.switch_every'", "0.0", "> 0"]),
    ("truth outside run",
     {"truth": [{"t_start": 0.0, "J": 2560.0}, {"t_start": 20.0, "J": 10240.0}]},
     ["'truth[1].t_start'", "20.0", "outside the run", "20.0"]),
    ("truth far outside run",
     {"truth": [{"t_start": 0.0, "J": 2560.0}, {"t_start": 300.0, "J": 10240.0}]},
     ["'truth[1].t_start'", "300.0", "outside the run"]),
    ("truth not from 0", {"truth": [{"t_start": 5.0, "J": 2560.0}]},
     ["'truth[0].t_start'", "5.0", "must be 0"]),
    ("truth not increasing",
     {"truth": [{"t_start": 0.0, "J": 2560.0}, {"t_start": 10.0, "J": 5120.0},
                {"t_start": 10.0, "J": 7680.0}]},
     ["'truth[2].t_start'", "10.0", "increase"]),
    ("negative truth t_start", {"truth": [{"t_start": -1.0, "J": 2560.0}]},
     ["'truth[0].t_start'", "-1.0", ">= 0"]),
    ("zero u_max", {"plant": {"u_max": 0.0}}, ["'plant.u_max'", "0.0", "> 0"]),
    ("negative u_max", {"plant": {"u_max": -2.0}}, ["'plant.u_max'", "-2.0", "> 0"]),
    ("infinite u_max", {"plant": {"u_max": float("inf")}},
     ["'plant.u_max'", "inf", "finite number"]),
    ("nan u_max", {"plant": {"u_max": float("nan")}}, ["'plant.u_max'", "nan", "finite number"]),
    ("string u_max", {"plant": {"u_max": "20 V"}}, ["'plant.u_max'", "'20 V'", "finite number"]),
    ("substeps without a truth", {"plant": {"substeps": 4}},
     ["'plant.substeps'", "4", "needs plant.truth"]),
    ("zero command limit", {"command": {"limit": 0.0}}, ["'command.limit'", "0.0", "> 0"]),
    ("infinite command limit", {"command": {"limit": float("inf")}},
     ["'command.limit'", "inf", "finite number"]),
    ("amplitude over 180", {"command": {"amplitude": 180.5}},
     ["'command.amplitude'", "180.5", "±180.0", "command.limit"]),
    ("amplitude over own limit", {"command": {"amplitude": 10.0, "limit": 5.0}},
     ["'command.amplitude'", "10.0", "±5.0", "command.limit"]),
    ("step over 180",
     {"command": {"amplitude": DELETE, "switch_every": DELETE,
                  "steps": [[0.0, 10.0], [5.0, -200.0]]}},
     ["'command.steps[1]'", "[5.0, -200.0]", "±180.0", "command.limit"]),
    ("step over own limit",
     {"command": {"amplitude": DELETE, "switch_every": DELETE, "limit": 15.0,
                  "steps": [[0.0, 15.0], [5.0, 15.5]]}},
     ["'command.steps[1]'", "[5.0, 15.5]", "±15.0", "command.limit"]),
]


@pytest.mark.parametrize(("overrides", "parts"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_validation_error_names_field_and_value(write_scenario, overrides, parts):
    path = write_scenario(overrides)
    with raises_naming(str(path), *parts):
        scenario.load(path)


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_section_that_is_not_a_table_names_the_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('dt = 0.1\nduration = 10.0\nplant = 3\n')
    with raises_naming("'plant'", "3", "table"):
        scenario.load(path)


def test_truth_that_is_not_a_list(tmp_path, write_scenario):
    text = write_scenario().read_text()
    head = text.split("[[truth]]")[0]
    path = tmp_path / "truth.toml"
    path.write_text('truth = "J0"\n' + head)
    with raises_naming("'truth'", "'J0'"):
        scenario.load(path)


def test_invalid_toml(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("dt = = 0.1\n")
    with raises_naming(str(path), "not valid TOML"):
        scenario.load(path)


def test_missing_file_and_unknown_name(tmp_path):
    missing = tmp_path / "nope.toml"
    with raises_naming(str(missing), "does not exist"):
        scenario.load(missing)
    with raises_naming("unknown scenario 'sim9'", "sim1", "sim2"):
        scenario.load("sim9")


# ---------------------------------------------------------------- duration overrides


def test_a_longer_duration_keeps_a_square_wave_switching(sim2, write_scenario, tmp_path):
    """with_duration is the file with another ``duration``: a square-wave command keeps
    switching to the new end (reference: sim2.toml with its duration line changed); explicit
    steps hold the last one and the last truth segment lasts."""
    longer = sim2.with_duration(125.0)
    k = np.arange(longer.steps)
    np.testing.assert_array_equal(longer.psi_cmd(), np.where((k // 100) % 2 == 0, 10.0, -10.0))
    J, _ = longer.true_parameters()
    np.testing.assert_array_equal(J[300:], 4 * J0)
    text = (resources.files("pac.core.scenarios") / "sim2.toml").read_text()
    edited = tmp_path / "sim2.toml"
    edited.write_text(text.replace("duration = 90.0", "duration = 125.0", 1))
    assert longer == scenario.load(edited)
    steps = scenario.load(write_scenario({"command": {
        "amplitude": DELETE, "switch_every": DELETE, "steps": [[0.0, 5.0], [12.0, -5.0]]}}))
    held = steps.with_duration(60.0)
    assert held.command == steps.command and held.psi_cmd()[-1] == -5.0
    assert steps.square_wave is None and sim2.square_wave == (10.0, 10.0)
