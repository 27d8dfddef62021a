"""``summary.json`` (docs/outputs.md, field by field; docs/summary.schema.json): identification
times per segment, errors and costs. Every key of a quantity with a unit ends in it (``_s``,
``_deg``, ``_deg2``, ``_V``); J and C are in lb·ft² and lb·ft²/s."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from pac.core import Array, BoolArray
from pac.core.scenario import Scenario
from pac.engine import outputs


def _over(a: Array, kept: BoolArray) -> Array:
    """``a (M, S, ...)`` at the kept ticks (``a`` itself when none is left out, so that a run
    without gaps keeps the very same arithmetic)."""
    return a if kept.all() else a[:, kept]


def segment_report(sc: Scenario, arrays: dict[str, Array]) -> list[dict[str, Any]]:
    """One entry per stretch of constant true parameters (:func:`pac.engine.outputs.segments`;
    README, "Ticks without a control"). Identification times are over the ticks that had a
    control: a tick without one (NaN posterior) never counts as reaching a threshold, and
    ``skipped_ticks`` says how many of the segment's it left out."""
    kept = outputs.control_ticks(arrays["x_hat"])
    mean_post = arrays["posterior"].mean(axis=0)  # (S, H); NaN at the ticks without control
    err = arrays["u"] - arrays["u_desired"]
    hyps = sc.hypotheses
    moving: Array | None = None  # a moving bank's mean posterior mass on the truth
    if "bank_J" in arrays:  # a moving bank: no column is one hypothesis throughout
        moving = outputs.mass_within(arrays["posterior"], arrays["bank_J"],
                                    arrays["J_true"]).mean(axis=0)
        segs = [replace(seg, to_p90=outputs.first_tick(moving[seg.k0:seg.k1] >= 0.9))
                for seg in outputs.segments(*sc.true_parameters())]
    else:
        segs = outputs.segments(*sc.true_parameters(), mean_post, [h.J for h in hyps],
                                [h.C for h in hyps])
    out = []
    for seg in segs:
        k0, k1, i = seg.k0, seg.k1, seg.true_index
        if moving is None:
            assert i is not None  # a scenario knows the truth and every hypothesis
            truth = mean_post[:, i]
        else:
            truth = moving
        settled = slice(k0 + seg.to_p90, k1) if seg.to_p90 is not None else slice(k1, k1)
        seg_kept = kept[k0:k1]
        end = np.flatnonzero(seg_kept)
        out.append({
            **outputs.segment_entry(seg, sc.t, sc.hypothesis_ids),
            "mean_posterior_true_end": float(truth[k0 + end[-1]]) if end.size else None,
            "control_rms_error_vs_known_J_after_p90_V":
                outputs.rms(_over(err[:, settled], kept[settled])),
            "skipped_ticks": int(seg_kept.size - seg_kept.sum()),
        })
    return out


def theta_segment_report(sc: Scenario, arrays: dict[str, Array]) -> list[dict[str, Any]]:
    """:func:`segment_report` of a model other than the paper's: the stretches of constant
    true θ (:func:`pac.engine.outputs.theta_segments`), each with θ by name and, per
    parameter, the time until the hypotheses holding its true value have posterior >= 0.9."""
    kept = outputs.control_ticks(arrays["x_hat"])
    mean_post = arrays["posterior"].mean(axis=0)
    err = arrays["u"] - arrays["u_desired"]
    hyp_theta = np.array([h.theta for h in sc.hypotheses])
    names = sc.model.parameters
    if "bank_theta" in arrays:
        return _moving_theta_segments(sc, arrays, kept, err)
    out = []
    for seg in outputs.theta_segments(sc.true_theta(), mean_post, hyp_theta):
        t0 = float(sc.t[seg.k0])

        def since(k: int | None, k0: int = seg.k0, t0: float = t0) -> float | None:
            return None if k is None else round(float(sc.t[k0 + k]) - t0, 10)

        settled = (slice(seg.k0 + seg.to_p90, seg.k1) if seg.to_p90 is not None
                   else slice(seg.k1, seg.k1))
        seg_kept = kept[seg.k0:seg.k1]
        end = np.flatnonzero(seg_kept)
        i = seg.true_index
        out.append({
            "t_start_s": round(t0, 10), "J_true": None, "C_true": None, "true_index": i,
            "true_id": sc.hypothesis_ids[i], "time_to_largest_s": since(seg.to_largest),
            "time_to_p90_s": since(seg.to_p90),
            "theta_true": dict(zip(names, seg.theta, strict=True)),
            "parameters": {p: {"true": seg.theta[j], "nearest": float(hyp_theta[i, j]),
                               "time_to_p90_s": since(seg.parameter_p90[j])}
                           for j, p in enumerate(names)},
            "mean_posterior_true_end": (float(mean_post[seg.k0 + end[-1], i]) if end.size
                                        else None),
            "control_rms_error_vs_known_J_after_p90_V":
                outputs.rms(_over(err[:, settled], kept[settled])),
            "skipped_ticks": int(seg_kept.size - seg_kept.sum()),
        })
    return out


def model_report(sc: Scenario, arrays: dict[str, Array], kept: BoolArray
                 ) -> dict[str, Any]:
    """The ``model`` entry of a model other than the paper's: the family, its parameters and
    states with their units, the control's unit, and the reference state's errors in its
    unit (eq. 10 for the estimate; the true state against the command)."""
    fam, r = sc.model, sc.model.reference_index
    x, xh = arrays["x_true"], arrays["x_hat"]
    mse_k = np.mean((_over(x, kept)[..., r] - _over(xh, kept)[..., r]) ** 2, axis=0)
    return {
        "factory": fam.factory, "truth": fam.truth,
        "parameters": dict(zip(fam.parameters, fam.parameter_units, strict=True)),
        "nominal": dict(zip(fam.parameters, fam.nominal, strict=True)),
        "states": list(fam.states), "units": list(fam.state_units),
        "reference": fam.reference, "control_unit": fam.control_unit,
        "reference_estimate_mse": float(np.mean(mse_k)) if mse_k.size else None,
        "reference_rms_error_vs_command": float(np.sqrt(np.mean(
            (x[..., r] - arrays["psi_cmd"]) ** 2))),
    }


def summarize(
    sc: Scenario,
    arrays: dict[str, Array],
    *,
    engine: str,
    mc: int,
    seed: int,
    wall_s: float,
    costs: dict[str, Array] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    x, xh = arrays["x_true"], arrays["x_hat"]
    kept = outputs.control_ticks(arrays["x_hat"])
    skipped = int(kept.size - kept.sum())
    if sc.model.factory != "auv-heading":
        return _clean(_summary_of_model(sc, arrays, kept, engine=engine, mc=mc, seed=seed,
                                        wall_s=wall_s, costs=costs, extra=extra))
    mse_k = np.mean((_over(x, kept)[..., 0] - _over(xh, kept)[..., 0]) ** 2, axis=0)  # eq. (10)
    u_err = _over(arrays["u"], kept) - _over(arrays["u_desired"], kept)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "engine": engine,
        "mc": mc,
        "steps": sc.steps,
        "dt_s": sc.dt,
        "seed": seed,
        "wall_s": wall_s,
        "hypotheses": [{"id": h.id, "J": h.J, "C": h.C} for h in sc.hypotheses],
        "segments": segment_report(sc, arrays),
        "ticks_without_control": skipped,
        "heading_estimate_mse_deg2": float(np.mean(mse_k)) if mse_k.size else None,
        "control_rms_error_vs_known_J_V": outputs.rms(u_err),
        "heading_rms_error_vs_command_deg": outputs.heading_rms(x, arrays["psi_cmd"]),
        # the estimate-based metrics leave out the ticks without a control; the heading error
        # and the eq. (4) cost are of the true trajectory under the applied u: every tick
        "skipped_ticks": {"heading_estimate_mse_deg2": skipped,
                          "control_rms_error_vs_known_J_V": skipped,
                          "heading_rms_error_vs_command_deg": 0, "cost": 0},
        "posterior_floor": sc.floor,
    }
    if costs:
        out["cost"] = {
            name: {"mean": float(np.mean(c)), "std": float(np.std(c))} for name, c in costs.items()
        }
        for name in ("adaptive", "nominal_J0", "fixed_bank"):
            if name in costs and "known_J" in costs:
                out["cost"][f"{name}_over_known_J"] = float(
                    np.mean(costs[name]) / np.mean(costs["known_J"]))
    if extra:
        out.update(extra)
    return _clean(out)


def _summary_of_model(sc: Scenario, arrays: dict[str, Array], kept: BoolArray, *,
                      engine: str, mc: int, seed: int, wall_s: float,
                      costs: dict[str, Array] | None, extra: dict[str, Any] | None
                      ) -> dict[str, Any]:
    """The summary of a model other than the paper's: the same keys, θ by name where the
    paper's has J and C, the heading's errors null and the reference state's in ``model``."""
    skipped = int(kept.size - kept.sum())
    u_err = _over(arrays["u"], kept) - _over(arrays["u_desired"], kept)
    names = sc.model.parameters
    out: dict[str, Any] = {
        "scenario": sc.name, "engine": engine, "mc": mc, "steps": sc.steps, "dt_s": sc.dt,
        "seed": seed, "wall_s": wall_s,
        "hypotheses": [{"id": h.id, "J": None, "C": None,
                        "theta": dict(zip(names, h.theta, strict=True))}
                       for h in sc.hypotheses],
        "segments": theta_segment_report(sc, arrays),
        "ticks_without_control": skipped,
        "heading_estimate_mse_deg2": None,
        "control_rms_error_vs_known_J_V": outputs.rms(u_err),
        "heading_rms_error_vs_command_deg": None,
        "skipped_ticks": {"heading_estimate_mse_deg2": skipped,
                          "control_rms_error_vs_known_J_V": skipped,
                          "heading_rms_error_vs_command_deg": 0, "cost": 0},
        "posterior_floor": sc.floor,
        "model": model_report(sc, arrays, kept),
    }
    if costs:
        out["cost"] = {
            name: {"mean": float(np.mean(c)), "std": float(np.std(c))} for name, c in costs.items()
        }
        for name in ("adaptive", "nominal_J0"):
            if name in costs and "known_J" in costs:
                out["cost"][f"{name}_over_known_J"] = float(
                    np.mean(costs[name]) / np.mean(costs["known_J"]))
    if extra:
        out.update(extra)
    return out


def _moving_theta_segments(sc: Scenario, arrays: dict[str, Array], kept: BoolArray,
                           err: Array) -> list[dict[str, Any]]:
    """:func:`theta_segment_report` of a moving bank, whose columns are slots, not
    hypotheses: per stretch of constant true θ, ``time_to_p90_s`` until the mean posterior
    mass on the slots within :data:`pac.engine.outputs.WITHIN` of θ in every parameter
    reaches 0.9, and that mass at its last tick with a control (no true hypothesis)."""
    theta_true = sc.true_theta()
    mass = outputs.mass_within(arrays["posterior"], arrays["bank_theta"], theta_true
                               ).mean(axis=0)  # (S,)
    change = np.r_[True, np.any(theta_true[1:] != theta_true[:-1], axis=1)]
    starts = np.flatnonzero(change).tolist()
    out = []
    for k0, k1 in zip(starts, [*starts[1:], sc.steps], strict=True):
        t0 = float(sc.t[k0])
        k90 = outputs.first_tick(mass[k0:k1] >= 0.9)
        settled = slice(k0 + k90, k1) if k90 is not None else slice(k1, k1)
        seg_kept = kept[k0:k1]
        end = np.flatnonzero(seg_kept)
        out.append({
            "t_start_s": round(t0, 10), "J_true": None, "C_true": None, "true_index": None,
            "true_id": None, "time_to_largest_s": None,
            "time_to_p90_s": None if k90 is None else round(float(sc.t[k0 + k90]) - t0, 10),
            "theta_true": dict(zip(sc.model.parameters, (float(v) for v in theta_true[k0]),
                                   strict=True)),
            "mean_posterior_true_end": float(mass[k0 + end[-1]]) if end.size else None,
            "control_rms_error_vs_known_J_after_p90_V":
                outputs.rms(_over(err[:, settled], kept[settled])),
            "skipped_ticks": int(seg_kept.size - seg_kept.sum()),
        })
    return out


def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats become null."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
