"""``summary.json`` of DESIGN §6: identification times per segment, errors and costs."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac.scenario import Scenario

Array = NDArray[np.float64]


def first_tick(mask: NDArray[np.bool_]) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def segment_report(sc: Scenario, arrays: dict[str, Array]) -> list[dict[str, Any]]:
    """One entry per stretch of constant true parameters (DESIGN §6)."""
    mean_post = arrays["posterior"].mean(axis=0)  # (S, H)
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
        out.append({
            "t_start": seg.t_start,
            "J_true": seg.J,
            "C_true": seg.C,
            "true_index": i,
            "true_id": sc.hypotheses[i].id,
            "time_to_largest_s": None if k_large is None else round(k_large * sc.dt, 10),
            "time_to_0.9_s": None if k_09 is None else round(k_09 * sc.dt, 10),
            "mean_posterior_true_end": float(p_true[-1]),
            "control_rms_error_identified": _rms(err[:, settled]),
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
    mse_k = np.mean((x[..., 0] - xh[..., 0]) ** 2, axis=0)  # eq. (10) per tick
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
        "mse_orientation_mean": float(np.mean(mse_k)),
        "control_rms_error": float(np.sqrt(np.mean((arrays["u"] - arrays["u_desired"]) ** 2))),
        "heading_rms_error": float(np.sqrt(np.mean((x[..., 0] - arrays["psi_cmd"]) ** 2))),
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
