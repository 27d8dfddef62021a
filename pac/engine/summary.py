"""``summary.json`` (docs/outputs.md, field by field; docs/summary.schema.json): identification
times per segment, errors and costs. Every key of a quantity with a unit ends in it (``_s``,
``_deg``, ``_deg2``, ``_V``); J and C are in lb·ft² and lb·ft²/s."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac.core.scenario import Scenario
from pac.engine import outputs

Array = NDArray[np.float64]


def _over(a: Array, kept: NDArray[np.bool_]) -> Array:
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


def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats become null."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
