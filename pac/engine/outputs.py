"""The outputs of docs/architecture.md §6: the directory contract (``summary.json`` and
``runs.npz``) and every derived output, each computed once, as pure functions of plain arrays.

Whoever produces the §6 outputs uses these: the engine (:mod:`pac.engine.simulate`), the
summary (:mod:`pac.engine.summary`), the figures, ``pac run`` (the plant's record made into
``runs.npz``), the plant's own record and the arrays rebuilt from a recording. A function that
would need wire messages takes their fields as plain data instead (this layer is below
:mod:`pac.wire`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac import files
from pac.core import Array, BoolArray
from pac.core.bank import FilterBank, measurement_covariance, measurement_matrix, noise_covariance
from pac.core.scenario import Scenario

# --------------------------------------------------------------------------- the directory

#: Arrays every ``runs.npz`` holds (docs/architecture.md §6); a distributed run adds ``alive``.
REQUIRED_ARRAYS = (
    "t", "z", "u", "u_desired", "x_true", "x_hat", "posterior", "J_true", "psi_cmd",
    "Phi", "G", "Qd", "R", "Hm", "x0_hat", "P0", "floor", "gains",
)


def write(out_dir: str | Path, arrays: dict[str, NDArray[Any]], summary: dict[str, Any]) -> Path:
    """Write ``summary.json`` and ``runs.npz`` into ``out_dir`` (created if needed), both or
    neither (:func:`pac.files.replacing_all`): a failed rewrite keeps the old pair."""
    out = Path(out_dir)
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"arrays missing from the output contract: {missing}")
    payload: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
    text = json.dumps(summary, indent=2) + "\n"
    with files.replacing_all([out / "runs.npz", out / "summary.json"]) as (npz, js):
        with npz.open("wb") as f:
            np.savez_compressed(f, **payload)
        js.write_text(text)
    return out


def read(out_dir: str | Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Read back what :func:`write` wrote."""
    out = Path(out_dir)
    if not (out / "runs.npz").is_file():
        raise FileNotFoundError(f"{out}: no runs.npz (write one with `pac simulate --out {out}`)")
    with np.load(out / "runs.npz") as data:
        arrays = {k: data[k] for k in data.files}
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    return arrays, summary


def read_json(path: str | Path) -> dict[str, Any]:
    """The JSON object in ``path``; empty if there is no such file."""
    p = Path(path)
    out: dict[str, Any] = json.loads(p.read_text()) if p.is_file() else {}
    return out


def bank_parameters(summary: Mapping[str, Any], H: int) -> tuple[list[str], Array, Array] | None:
    """ids, J (H,) and C (H,) of the bank's hypotheses as ``summary.json`` lists them; None if
    it does not list ``H`` of them (a summary written without the scenario)."""
    hyps = summary.get("hypotheses") or []
    if len(hyps) != H:
        return None
    ids = [str(h.get("id", i)) for i, h in enumerate(hyps)]
    J = np.array([np.nan if h.get("J") is None else float(h["J"]) for h in hyps])
    C = np.array([np.nan if h.get("C") is None else float(h["C"]) for h in hyps])
    return ids, J, C


# --------------------------------------------------------------------------- runs.npz blocks


def model_arrays(sc: Scenario, fb: FilterBank) -> dict[str, Array]:
    """The model block of ``runs.npz``, with which anyone can re-verify the posterior from z
    and u: each hypothesis's Φ_i, G_i (eq. 3; the first tick's: a hypothesis's model does not
    change), Qd, R, Hm, x0_hat, P0, the floor and the LQ gains L_i(k) (H, S, 3); with one
    output R is its variance and Hm the row (n,), with p outputs R (p, p) and Hm (p, n). ``fb`` is
    the scenario's reference bank (:func:`pac.engine.loops.reference_bank`), whose first H
    filters are the hypotheses."""
    H = len(sc.hypotheses)
    return {
        "Phi": fb.Phi[:H, 0], "G": fb.G[:H, 0], "Qd": noise_covariance(sc),
        **({"R": np.array(sc.R), "Hm": measurement_matrix(sc)[0]} if sc.model.p == 1 else
           {"R": measurement_covariance(sc), "Hm": measurement_matrix(sc)}),
        "x0_hat": np.asarray(sc.x0_hat, dtype=float), "P0": np.array(sc.P0),
        "floor": np.array(sc.floor), "gains": fb.lq_gain[:H],
    }


def theta_arrays(sc: Scenario) -> dict[str, Array]:
    """For a model other than the paper's (whose J_true and the summary's J, C say it all):
    ``theta (H, P)`` of the hypotheses and ``theta_true (S, P)``, the parameters in the order
    of ``summary["model"]["parameters"]``."""
    if sc.model.factory == "auv-heading":
        return {}
    return {"theta": np.array([h.theta for h in sc.hypotheses], dtype=float),
            "theta_true": sc.true_theta()}


#: What the arrays keep of the fused control applied at a tick: its posterior (wid -> p),
#: the wids alive in it and its fused estimate x̂(k|k).
AppliedControl = tuple[Mapping[str, float], Collection[str], Sequence[float]]


def control_arrays(ids: Sequence[str], controls: Sequence[AppliedControl | None], *,
                   first_tick: int = 0, n: int | None = None
                   ) -> tuple[Array, BoolArray, Array]:
    """``posterior (S, H)``, ``alive (S, H)`` and ``x_hat (S, n)`` rebuilt from the control
    applied at each tick, the columns in the order of ``ids``; n the model's state size
    (None: the length of the first control's estimate, 3 without one). A tick without a control
    (None) is a gap: NaN posterior and estimate, nobody alive; a hypothesis the control does
    not name has posterior 0 (a fallback names none). Alive wids outside ``ids`` are not
    hypotheses of the bank and are left out.

    Raises ValueError if a control's posterior names a wid outside ``ids`` (its tick is
    ``first_tick`` + its index)."""
    S, H = len(controls), len(ids)
    col = {wid: i for i, wid in enumerate(ids)}
    post = np.full((S, H), np.nan)
    alive = np.zeros((S, H), dtype=bool)
    if n is None:
        n = next((len(c[2]) for c in controls if c is not None), 3)
    x_hat = np.full((S, n), np.nan)
    for k, c in enumerate(controls):
        if c is None:
            continue
        p, live, x = c
        unknown = sorted(set(p) - set(col))
        if unknown:
            raise ValueError(f"the control of tick {first_tick + k} names hypotheses "
                             f"{unknown} not in {list(ids)}")
        post[k] = 0.0
        for wid, p_i in p.items():
            post[k, col[wid]] = p_i
        for wid in live:
            if wid in col:
                alive[k, col[wid]] = True
        x_hat[k] = x
    return post, alive, x_hat


# --------------------------------------------------------------------------- ticks


def first_tick(mask: BoolArray) -> int | None:
    """Index of the first True of ``mask``; None if there is none."""
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def control_ticks(x_hat: Array) -> BoolArray:
    """(S,) True at the ticks that had a control in every run of ``x_hat (M, S, 3)``: a tick a
    distributed run missed holds NaN in ``x_hat`` (and the posterior); the in-process engine
    misses none."""
    kept: BoolArray = np.logical_not(np.isnan(x_hat[..., 0]).any(axis=0))
    return kept


# --------------------------------------------------------------------------- segments


def true_hypothesis(J: float | None, C: float | None, hyp_J: Sequence[float],
                    hyp_C: Sequence[float]) -> int | None:
    """Index of the hypothesis (``hyp_J[i]``, ``hyp_C[i]``) that is the truth (J, C): the
    equal one, else the nearest in relative distance |ln(J_i/J)| + |ln(C_i/C)| (the estimator
    converges to the closest model, paper §III).

    With C not known (None or NaN; a recording's truth carries J alone) or a hypothesis's C
    not known, the nearest in J, but only if no other hypothesis has that J: in a J × C grid
    the truth's J alone does not tell the hypotheses apart (None). None also without
    hypotheses, or when the truth's J or a hypothesis's J is not known (NaN)."""
    if J is None or not J > 0 or not hyp_J or not all(j > 0 for j in hyp_J):
        return None
    d_J = [abs(math.log(j / J)) for j in hyp_J]
    if C is not None and C > 0 and len(hyp_C) == len(hyp_J) and all(c > 0 for c in hyp_C):
        return int(np.argmin([d + abs(math.log(c / C)) for d, c in zip(d_J, hyp_C,
                                                                      strict=True)]))
    i = int(np.argmin(d_J))
    return i if sum(j == hyp_J[i] for j in hyp_J) == 1 else None


@dataclass(frozen=True)
class Segment:
    """Ticks [k0, k1) of constant true parameters, the hypothesis that is the truth there and
    how many ticks from k0 it took to identify it."""

    k0: int
    k1: int
    J: float | None  # None: no tick has a truth
    C: float | None  # None: not known
    true_index: int | None  # see true_hypothesis
    to_largest: int | None  # first tick (from k0) at which its posterior is the largest
    to_p90: int | None  # first tick (from k0) at which its posterior is >= 0.9


def segments(J_true: Array, C_true: Array | None = None, posterior: Array | None = None,
             hyp_J: Sequence[float] = (), hyp_C: Sequence[float] = ()) -> list[Segment]:
    """The stretches of constant truth (J_true(k), C_true(k)) of ``(S,)`` arrays, each with its
    true hypothesis (:func:`true_hypothesis`) and, given ``posterior (S, H)`` (the mean over
    runs), its identification ticks. A NaN posterior (a tick without a control) never
    reaches a threshold.

    A tick without a truth (NaN J: missing from a recording) continues the stretch before it;
    ticks before the first truth belong to no stretch; with no truth at all, one stretch over
    every tick with J None. ``C_true`` None or NaN: C not known."""
    J = np.asarray(J_true, dtype=float)
    S = J.size
    C = np.full(S, np.nan) if C_true is None else np.asarray(C_true, dtype=float)
    known = np.flatnonzero(np.isfinite(J))
    if not S:
        return []
    if not known.size:
        return [Segment(0, S, None, None, None, None, None)]
    Jk, Ck = J[known], C[known]
    same_C = (Ck[1:] == Ck[:-1]) | (np.isnan(Ck[1:]) & np.isnan(Ck[:-1]))
    starts = known[np.r_[True, (Jk[1:] != Jk[:-1]) | ~same_C]].tolist()
    out = []
    for k0, k1 in zip(starts, [*starts[1:], S], strict=True):
        J0, C0 = float(J[k0]), float(C[k0])
        C_seg = C0 if math.isfinite(C0) else None
        i = true_hypothesis(J0, C_seg, hyp_J, hyp_C)
        k_large = k_p90 = None
        if i is not None and posterior is not None:
            p = posterior[k0:k1]
            p_true = p[:, i]
            others = np.delete(p, i, axis=1)
            k_large = first_tick(p_true > (others.max(axis=1) if others.shape[1] else -np.inf))
            k_p90 = first_tick(p_true >= 0.9)
        out.append(Segment(k0, k1, J0, C_seg, i, k_large, k_p90))
    return out


def nearest_theta(theta: Array, hyp_theta: Array) -> int:
    """Index of the hypothesis nearest the truth ``theta (P,)`` among ``hyp_theta (H, P)``:
    the least relative distance Σ_p |θ_i,p − θ_p| / |θ_p| (|θ_i,p| where θ_p = 0); the equal
    one when there is one."""
    scale = np.where(theta != 0.0, np.abs(theta), 1.0)
    return int(np.argmin(np.sum(np.abs(hyp_theta - theta) / scale, axis=1)))


@dataclass(frozen=True)
class ThetaSegment:
    """Ticks [k0, k1) of constant true θ of any model, its nearest hypothesis and the ticks
    from k0 to its identification, jointly (``to_p90``) and per parameter: ``parameter_p90
    [p]`` is the first tick at which the posterior mass of the hypotheses that share the
    true hypothesis's value of parameter p is >= 0.9."""

    k0: int
    k1: int
    theta: tuple[float, ...]
    true_index: int
    to_largest: int | None
    to_p90: int | None
    parameter_p90: tuple[int | None, ...]


def theta_segments(theta_true: Array, posterior: Array, hyp_theta: Array
                   ) -> list[ThetaSegment]:
    """The stretches of constant ``theta_true (S, P)`` with the identification ticks of the
    mean posterior ``posterior (S, H)`` over the bank ``hyp_theta (H, P)``."""
    S = theta_true.shape[0]
    change = np.any(theta_true[1:] != theta_true[:-1], axis=1)
    starts = [0, *(np.flatnonzero(change) + 1).tolist()]
    out = []
    for k0, k1 in zip(starts, [*starts[1:], S], strict=True):
        theta = theta_true[k0]
        i = nearest_theta(theta, hyp_theta)
        p = posterior[k0:k1]
        others = np.delete(p, i, axis=1)
        k_large = first_tick(p[:, i] > (others.max(axis=1) if others.shape[1] else -np.inf))
        per = tuple(first_tick(p[:, hyp_theta[:, j] == hyp_theta[i, j]].sum(axis=1) >= 0.9)
                    for j in range(hyp_theta.shape[1]))
        out.append(ThetaSegment(k0, k1, tuple(float(v) for v in theta), i, k_large,
                                first_tick(p[:, i] >= 0.9), per))
    return out


#: A moving bank's slot counts as the truth when its J is within this fraction of the true J:
#: |J / J_true − 1| <= WITHIN (docs/moving-bank.md, "Claims"); another model's when every
#: parameter of θ is.
WITHIN = 0.15


def slot_parameters(sc: Scenario, arrays: Mapping[str, Array]) -> tuple[Array, Array]:
    """What a moving bank's identification compares (:func:`within`): the slots' J and the
    true J(k) for the paper's θ = (J, C) (``bank_J (M, S, N)``, ``J_true (S,)``), every
    parameter for another model's (``bank_theta (M, S, N, P)``, θ_true ``(S, P)``)."""
    if "bank_J" in arrays:
        return arrays["bank_J"], arrays["J_true"]
    return arrays["bank_theta"], sc.true_theta()


def within(bank_J: Array, J_true: Array, tolerance: float = WITHIN) -> BoolArray:
    """``bank_J (M, S, N)`` (the θ of every slot at every tick): whether the slot's J is within
    ``tolerance`` of the true J(k) ``J_true (S,)``; with θ, ``bank_J (M, S, N, P)`` and
    ``J_true (S, P)``, whether every parameter is."""
    truth = np.asarray(J_true)
    if truth.ndim == 1:
        out: BoolArray = np.abs(bank_J / truth[:, None] - 1.0) <= tolerance
        return out
    every: BoolArray = np.all(np.abs(bank_J / truth[:, None, :] - 1.0) <= tolerance,
                                      axis=-1)
    return every


def mass_within(posterior: Array, bank_J: Array, J_true: Array,
                tolerance: float = WITHIN) -> Array:
    """(M, S) the posterior mass on the slots within ``tolerance`` of the true J."""
    out: Array = np.sum(np.where(within(bank_J, J_true, tolerance), posterior, 0.0), axis=-1)
    return out


def moving_identification(t: Array, posterior: Array, bank_J: Array, J_true: Array,
                          tolerance: float = WITHIN) -> list[dict[str, Any]]:
    """Per stretch of constant true J (:func:`segments`), how long a moving bank took from its
    start: ``time_to_held_s`` until every run's bank holds a slot within ``tolerance`` of the
    true J, ``time_to_p90_s`` until the mean over runs of the posterior mass on such slots
    reaches 0.9 (None: never), and that mean mass at the stretch's last tick. With θ
    (:func:`slot_parameters` of another model) the stretches are of constant θ, every
    parameter within ``tolerance``, and ``J_true`` is None."""
    held: BoolArray = np.all(np.any(within(bank_J, J_true, tolerance), axis=-1),
                                      axis=0)  # (S,)
    mass = mass_within(posterior, bank_J, J_true, tolerance).mean(axis=0)  # (S,)
    truth = np.asarray(J_true)
    if truth.ndim == 1:
        stretches = [(seg.k0, seg.k1, seg.J) for seg in segments(truth)]
    else:
        change = np.r_[True, np.any(truth[1:] != truth[:-1], axis=1)]
        starts = np.flatnonzero(change).tolist()
        stretches = [(k0, k1, None) for k0, k1 in zip(starts, [*starts[1:], truth.shape[0]],
                                                      strict=True)]
    out = []
    for k0_, k1_, J_seg in stretches:
        t0 = float(t[k0_])

        def since(k: int | None, k0: int = k0_, t0: float = t0) -> float | None:
            return None if k is None else round(float(t[k0 + k]) - t0, 10)

        out.append({"t_start_s": round(t0, 10), "J_true": J_seg,
                    "time_to_held_s": since(first_tick(held[k0_:k1_])),
                    "time_to_p90_s": since(first_tick(mass[k0_:k1_] >= 0.9)),
                    "mean_mass_within_end": float(mass[k1_ - 1])})
    return out


def segment_entry(seg: Segment, t: Array, ids: Sequence[str]) -> dict[str, Any]:
    """The ``segments`` entry of ``summary.json`` (docs/outputs.md): start time, truth,
    true hypothesis and the times from the start until it is identified, at the tick times
    ``t (S,)`` (seconds rounded to 1e-10, so that k·dt reads as written)."""
    t0 = float(t[seg.k0])

    def since(k: int | None) -> float | None:
        return None if k is None else round(float(t[seg.k0 + k]) - t0, 10)

    i = seg.true_index
    return {"t_start_s": round(t0, 10), "J_true": seg.J, "C_true": seg.C, "true_index": i,
            "true_id": None if i is None else ids[i],
            "time_to_largest_s": since(seg.to_largest), "time_to_p90_s": since(seg.to_p90)}


# --------------------------------------------------------------------------- errors


def rms(a: NDArray[Any]) -> float | None:
    """Root mean square of every element; None if there is none."""
    return float(np.sqrt(np.mean(a**2))) if a.size else None


def heading_rms(x_true: Array, psi_cmd: Array) -> float:
    """rms over runs and ticks of the true heading minus the command [deg]: ``x_true (..., S,
    3)``, ``psi_cmd (S,)`` (or any other heading to compare with, tick by tick)."""
    return float(np.sqrt(np.mean((x_true[..., 0] - psi_cmd) ** 2)))
