"""Ticks without a control are gaps, not zeros: the plant's record
(``TrajectoryRecorder.arrays``) and the summary metrics over records with such ticks
(docs/protocol.md §11, summary.json).

References: the plant's documented record of a missed tick (NaN estimate and posterior, the
held control); each metric recomputed here by hand over the ticks that had a control."""

from __future__ import annotations

from pathlib import Path

import messages
import numpy as np
import pytest

from pac import wire
from pac.core import scenario
from pac.engine.simulate import simulate
from pac.engine.summary import summarize
from pac.plant.service import TrajectoryRecorder

SC = scenario.load("sim1")


def fusion_control(k: int, post: dict[str, float], *, fallback: bool = False
                   ) -> wire.FusionControl:
    return messages.fusion_control(
        k, 0.1 * k, run="r", posterior=post, x=(float(k), 0.5, 0.0), fallback=fallback,
        missing=tuple(w for w in SC.hypothesis_ids if w not in post))


def test_recorder_a_missed_tick_is_nan_with_the_held_control(tmp_path: Path) -> None:
    rec = TrajectoryRecorder(SC, tmp_path / "plant_record.msgpack")
    ids = SC.hypothesis_ids
    uniform = {w: 1.0 / len(ids) for w in ids}
    controls = [fusion_control(0, uniform), fusion_control(1, {"j1": 0.7, "j2": 0.3}), None,
                fusion_control(3, {}, fallback=True)]
    u_applied = [0.0, 0.1, 0.1, 0.0]  # tick 2: the plant held u(1); tick 3: the fallback u = 0
    for k, (c, u) in enumerate(zip(controls, u_applied, strict=True)):
        rec.add(k, 0.1 * k, (0.5 * k,), 10.0, np.array([0.5 * k, 0.0, 0.0]), SC.J_nominal, c, u,
                None if c is None else 0.01, 100.0 + k)
    rec.close()
    a = rec.arrays()
    np.testing.assert_array_equal(a["missed"], [False, False, True, False])
    assert np.isnan(a["x_hat"][2]).all() and np.isnan(a["posterior"][2]).all()
    assert not a["alive"][2].any()
    assert a["u"][2] == a["u"][1] == 0.1  # as applied: held
    np.testing.assert_array_equal(a["posterior"][1], [0.7, 0.3, 0.0, 0.0])
    np.testing.assert_array_equal(a["alive"][1], [True, True, False, False])
    np.testing.assert_array_equal(a["x_hat"][1], [1.0, 0.5, 0.0])
    # a fallback had a control: an estimate, and a posterior of no hypothesis (zeros)
    assert not a["missed"][3] and a["fallback"][3]
    np.testing.assert_array_equal(a["posterior"][3], 0.0)
    np.testing.assert_array_equal(a["x_hat"][3], [3.0, 0.5, 0.0])
    assert np.isnan(a["latency_s"][2]) and a["applied_fid"][2] == ""


@pytest.fixture(scope="module")
def sim2_one_run() -> dict[str, np.ndarray]:
    sc = scenario.load("sim2").with_duration(40.0)
    return simulate(sc, mc=1, seed=3, compare=False).arrays


def with_gaps(arrays: dict[str, np.ndarray], ticks: np.ndarray) -> dict[str, np.ndarray]:
    out = {k: np.array(v) for k, v in arrays.items()}
    out["x_hat"][:, ticks] = np.nan
    out["posterior"][:, ticks] = np.nan
    return out


def test_summary_leaves_out_the_ticks_without_control(
        sim2_one_run: dict[str, np.ndarray]) -> None:
    sc = scenario.load("sim2").with_duration(40.0)
    k_change = sc.tick_of(30.0)
    ref = summarize(sc, sim2_one_run, engine="inprocess", mc=1, seed=3, wall_s=0.0)
    k09 = k_change + round(ref["segments"][1]["time_to_p90_s"] / sc.dt)
    # 2 s without control early on, and the ticks around the second segment's crossing of 0.9
    gap = np.r_[np.arange(50, 70), np.arange(k09 - 3, k09 + 5)]
    a = with_gaps(sim2_one_run, gap)
    s = summarize(sc, a, engine="distributed", mc=1, seed=3, wall_s=0.0)
    kept = np.ones(sc.steps, dtype=bool)
    kept[gap] = False

    assert s["ticks_without_control"] == gap.size == 28
    assert s["skipped_ticks"] == {"heading_estimate_mse_deg2": 28,
                                  "control_rms_error_vs_known_J_V": 28,
                                  "heading_rms_error_vs_command_deg": 0, "cost": 0}
    x, xh = a["x_true"][0, :, 0], a["x_hat"][0, :, 0]
    assert s["heading_estimate_mse_deg2"] == pytest.approx(np.mean((x - xh)[kept] ** 2),
                                                           rel=1e-12)
    e = (a["u"] - a["u_desired"])[0]
    assert s["control_rms_error_vs_known_J_V"] == pytest.approx(np.sqrt(np.mean(e[kept] ** 2)),
                                                                rel=1e-12)
    heading = "heading_rms_error_vs_command_deg"
    assert s[heading] == ref[heading]  # of the truth: every tick
    assert [g["skipped_ticks"] for g in s["segments"]] == [20, 8]
    # identification: a NaN tick never reaches the threshold; the first kept tick that does
    p_true = a["posterior"][0, k_change:, 3]  # j4 = 4·J0, the truth from 30 s (sim2.toml)
    first = int(np.flatnonzero(kept[k_change:] & (np.nan_to_num(p_true) >= 0.9))[0])
    assert first == k09 + 5 - k_change
    assert s["segments"][1]["time_to_p90_s"] == pytest.approx(first * sc.dt, abs=1e-9)
    for key in ("time_to_largest_s", "time_to_p90_s", "mean_posterior_true_end"):
        assert s["segments"][0][key] == ref["segments"][0][key], key  # identified before 5 s
    assert ref["ticks_without_control"] == 0 and ref["skipped_ticks"]["cost"] == 0


def test_summary_of_a_run_without_any_control(sim2_one_run: dict[str, np.ndarray]) -> None:
    sc = scenario.load("sim2").with_duration(40.0)
    a = with_gaps(sim2_one_run, np.arange(sc.steps))
    s = summarize(sc, a, engine="distributed", mc=1, seed=3, wall_s=0.0)
    assert s["ticks_without_control"] == sc.steps
    assert s["heading_estimate_mse_deg2"] is None and s["control_rms_error_vs_known_J_V"] is None
    assert all(g["time_to_largest_s"] is None and g["time_to_p90_s"] is None
               and g["mean_posterior_true_end"] is None for g in s["segments"])
