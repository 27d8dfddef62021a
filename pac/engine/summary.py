"""``summary.json`` of docs/architecture.md §6: identification times per segment, errors and
costs."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac.core.scenario import Scenario

Array = NDArray[np.float64]


def first_tick(mask: NDArray[np.bool_]) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def control_ticks(arrays: dict[str, Array]) -> NDArray[np.bool_]:
    """(S,) True at the ticks that had a control in every run: a tick a distributed run
    missed holds NaN in ``x_hat`` (and the posterior); the in-process engine misses none."""
    kept: NDArray[np.bool_] = np.logical_not(np.isnan(arrays["x_hat"][..., 0]).any(axis=0))
    return kept


def _over(a: Array, kept: NDArray[np.bool_]) -> Array:
    """``a (M, S, ...)`` at the kept ticks (``a`` itself when none is left out, so that a run
    without gaps keeps the very same arithmetic)."""
    return a if kept.all() else a[:, kept]


def segment_report(sc: Scenario, arrays: dict[str, Array]) -> list[dict[str, Any]]:
    """One entry per stretch of constant true parameters (README, "Ticks without a control").
    Identification times are over the ticks that had a control: a tick without one (NaN
    posterior) never counts as reaching a threshold, and ``skipped_ticks`` says how many of
    the segment's it left out."""
    kept = control_ticks(arrays)
    mean_post = arrays["posterior"].mean(axis=0)  # (S, H); NaN at the ticks without control
    err = arrays["u"] - arrays["u_desired"]
    out = []
    bounds = [sc.tick_of(s.t_start) for s in sc.truth] + [sc.steps]
    for seg, k0, k1 in zip(sc.truth, bounds[:-1], bounds[1:], strict=True):
        i = sc.true_index(seg)
        p_true = mean_post[k0:k1, i]
        others = np.delete(mean_post[k0:k1], i, axis=1)
        largest = p_true > (others.max(axis=1) if others.shape[1] else -np.inf)
        k_large = first_tick(largest)
        k_09 = first_tick(p_true >= 0.9)
        settled = slice(k0 + k_09, k1) if k_09 is not None else slice(k1, k1)
        seg_kept = kept[k0:k1]
        end = np.flatnonzero(seg_kept)
        out.append({
            "t_start": seg.t_start,
            "J_true": seg.J,
            "C_true": seg.C,
            "true_index": i,
            "true_id": sc.hypotheses[i].id,
            "time_to_largest_s": None if k_large is None else round(k_large * sc.dt, 10),
            "time_to_0.9_s": None if k_09 is None else round(k_09 * sc.dt, 10),
            "mean_posterior_true_end": float(p_true[end[-1]]) if end.size else None,
            "control_rms_error_identified": _rms(_over(err[:, settled], kept[settled])),
            "skipped_ticks": int(seg_kept.size - seg_kept.sum()),
        })
    return out


def _rms(a: Array) -> float | None:
    return float(np.sqrt(np.mean(a**2))) if a.size else None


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
    kept = control_ticks(arrays)
    skipped = int(kept.size - kept.sum())
    mse_k = np.mean((_over(x, kept)[..., 0] - _over(xh, kept)[..., 0]) ** 2, axis=0)  # eq. (10)
    u_err = _over(arrays["u"], kept) - _over(arrays["u_desired"], kept)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "engine": engine,
        "mc": mc,
        "steps": sc.steps,
        "dt": sc.dt,
        "seed": seed,
        "wall_s": wall_s,
        "hypotheses": [{"id": h.id, "J": h.J, "C": h.C} for h in sc.hypotheses],
        "segments": segment_report(sc, arrays),
        "ticks_without_control": skipped,
        "mse_orientation_mean": float(np.mean(mse_k)) if mse_k.size else None,
        "control_rms_error": _rms(u_err),
        "heading_rms_error": float(np.sqrt(np.mean((x[..., 0] - arrays["psi_cmd"]) ** 2))),
        # the estimate-based metrics leave out the ticks without a control; the heading error
        # and the eq. (4) cost are of the true trajectory under the applied u: every tick
        "skipped_ticks": {"mse_orientation_mean": skipped, "control_rms_error": skipped,
                          "heading_rms_error": 0, "cost": 0},
        "floor": sc.floor,
    }
    if costs:
        out["cost"] = {
            name: {"mean": float(np.mean(c)), "std": float(np.std(c))} for name, c in costs.items()
        }
        if "adaptive" in costs and "desired" in costs:
            out["cost"]["adaptive_over_desired"] = float(
                np.mean(costs["adaptive"]) / np.mean(costs["desired"])
            )
        if "nominal" in costs and "desired" in costs:
            out["cost"]["nominal_over_desired"] = float(
                np.mean(costs["nominal"]) / np.mean(costs["desired"])
            )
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
