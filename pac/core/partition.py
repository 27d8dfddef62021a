"""Lainiotis partitioning: posterior over hypotheses (eq. 6) and the fused control (eq. 5).

All in the log domain, batched over leading axes, hypotheses on the last axis. ``alive`` masks
select the hypotheses A(k) that reported for a tick; the others carry no probability (−inf) and
are left out of the normalization, so the fusion renormalizes over whoever is alive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pac.core import Array, BoolArray

_NEG_INF = -math.inf


def uniform_log_prior(n: int, batch: tuple[int, ...] = ()) -> Array:
    """log p_i(−1) = −ln n for every hypothesis."""
    return np.full((*batch, n), -np.log(n))


def normalize_log(logw: Array, alive: BoolArray | None = None) -> Array:
    """log w_i − logsumexp_{j∈A} log w_j; entries outside ``alive`` become −inf.

    A batch row with no alive hypothesis (or all −inf) comes back all −inf.
    """
    logw = np.asarray(logw, dtype=float)
    if alive is not None:
        logw = np.where(alive, logw, -np.inf)
    peak = np.max(logw, axis=-1, keepdims=True)
    if np.all(np.isfinite(peak)):  # fast path: every row has a live hypothesis
        fast: Array = logw - (peak + np.log(np.sum(np.exp(logw - peak), axis=-1, keepdims=True)))
        return fast
    peak = np.where(np.isfinite(peak), peak, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lse = peak + np.log(np.sum(np.exp(logw - peak), axis=-1, keepdims=True))
        out: Array = logw - lse
    return np.where(np.isfinite(lse), out, -np.inf)


def apply_floor(logp: Array, floor: float, alive: BoolArray | None = None) -> Array:
    """p = max(p, ε) over the alive hypotheses (all when ``alive`` is None), then p / Σp
    (docs/architecture.md §4), for a normalized ``logp``.

    The floor keeps every alive hypothesis recoverable after the posterior has collapsed,
    which lets the bank follow a change of J (Simulation II); even a hypothesis at probability
    exactly 0 comes back to ε. Done in the linear domain, which is safe here: every value is
    raised to at least ε. ``floor = 0`` returns ``logp``.
    """
    if floor <= 0.0:
        return logp
    p = np.maximum(np.exp(logp), floor)
    if alive is not None:
        p = np.where(alive, p, 0.0)
    total = np.sum(p, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        out: Array = np.where(total > 0, np.log(p / total), -np.inf)  # all dead: all −inf
    return out


def markov_prior(logp: Array, switch_probability: float) -> Array:
    """Prediction through a symmetric Markov switching chain.

    p⁻_i = (1 − s) p_i + s/(n − 1) Σ_{j≠i} p_j, computed in the log domain. ``s = 0``
    returns ``logp`` unchanged.
    """
    n = logp.shape[-1]
    if switch_probability <= 0.0 or n < 2:
        return logp
    s = switch_probability
    stay, move = np.log1p(-s), np.log(s / (n - 1))
    logT = np.full((n, n), move)
    np.fill_diagonal(logT, stay)
    # logsumexp_j (log p_j + log T_ji)
    a = logp[..., :, None] + logT
    peak = np.max(a, axis=-2, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0)
    with np.errstate(divide="ignore"):
        out: Array = (peak + np.log(np.sum(np.exp(a - peak), axis=-2, keepdims=True)))[..., 0, :]
    return out


def posterior_update(
    logp_prev: Array,
    loglik: Array,
    *,
    floor: float,
    switch_probability: float = 0.0,
    alive: BoolArray | None = None,
    held: BoolArray | None = None,
) -> Array:
    """One step of eq. (6) in the log domain:

    log p_i(k) = log p_i(k−1) + ℓ_i − logsumexp_{j∈A(k)} (log p_j(k−1) + ℓ_j),

    optionally preceded by a Markov switching prior and followed by the floor. Hypotheses
    outside ``alive`` get −inf — except those in ``held``: still in the bank but without a
    report this tick (a late one), they keep p_i(k−1) and the alive ones share the rest,
    1 − Σ_held p_j(k−1), by eq. (6). The floor applies to alive and held hypotheses.
    """
    prior = markov_prior(logp_prev, switch_probability)
    a = prior + loglik
    if alive is None and floor > 0.0:
        # Fast path of the engine, same result: subtracting the row maximum makes the most
        # likely hypothesis exp(0) = 1, and any that underflow to 0 are raised to ε anyway.
        a -= a.max(axis=-1, keepdims=True)
        p = np.exp(a, out=a)
        p /= p.sum(axis=-1, keepdims=True)
        np.maximum(p, floor, out=p)
        p /= p.sum(axis=-1, keepdims=True)
        return np.log(p, out=p)
    if held is None or alive is None or not np.any(held & ~alive):
        return apply_floor(normalize_log(a, alive), floor, alive)
    held = held & ~alive
    with np.errstate(divide="ignore"):
        mass_alive = np.logaddexp.reduce(np.where(alive, prior, -np.inf), axis=-1,
                                         keepdims=True)
    tracked = alive | held
    out = np.where(alive, normalize_log(a, alive) + mass_alive, np.where(held, prior, -np.inf))
    return apply_floor(normalize_log(out, tracked), floor, tracked)


def floored_update(p_prev: Array, quad: Array, norm: Array, floor: float, out: Array) -> Array:
    """Eq. (6) followed by the floor ε > 0, in the linear domain, hypotheses on axis 0 (the
    engine's bank-major layout ``(n, runs)``), for the likelihoods of eq. (7) given as
    e^ℓ_i = g_i e^(−q_i): ``norm`` g_i = (2π S_i)^(−½), ``quad`` q_i = ν_i² / (2 S_i):

        a_i = p_i(k−1) g_i e^(q_min − q_i),   p_i(k) = max(a_i, ε Σ_j a_j) / Σ_j max(a_j, ε Σ a)

    i.e. max(p_i, ε) renormalized, as :func:`posterior_update` with ``floor = ε`` (to rounding).
    Every exponent is ≤ 0 and the best-fitting hypothesis keeps a_i = p_i g_i > 0, since the
    floor holds every p_i(k−1) ≥ ε / (1 + nε): nothing overflows and the sum never vanishes.
    ``quad`` is the work buffer (overwritten); returns ``out``.
    """
    a = np.subtract(np.minimum.reduce(quad, axis=0), quad, out=quad)
    np.exp(a, out=a)
    a *= p_prev
    a *= norm
    total = np.add.reduce(a, axis=0)
    total *= floor
    np.maximum(a, total, out=a)
    np.add.reduce(a, axis=0, out=total)
    posterior: Array = np.divide(a, total, out=out)
    return posterior


def enter_at_floor(logp: Array, index: int, floor: float) -> Array:
    """A hypothesis (re)joining the bank enters with probability ε (or 1/n when ε = 0) and the
    others are renormalized around it."""
    n = logp.shape[-1]
    p_new = floor if floor > 0.0 else 1.0 / n
    others = np.isfinite(logp)
    others[..., index] = False
    rest = normalize_log(logp, others) + np.log1p(-p_new)
    out = np.where(others, rest, -np.inf)
    out[..., index] = np.where(np.any(others, axis=-1), np.log(p_new), 0.0)
    return out


def fuse_control(p: Array, u: Array, *, axis: int = -1, out: Array | None = None) -> Array:
    """û = Σ_i p_i u_i (eq. 5), hypotheses on ``axis``; the fused estimate Σ_i p_i x̂_i too."""
    fused: Array = np.add.reduce(np.multiply(p, u), axis=axis, out=out)
    return fused


def fuse_estimate(p: Array, x: Array, P: Array) -> tuple[Array, Array]:
    """x̂ = Σ p_i x̂_i and P = Σ p_i (P_i + (x̂_i − x̂)(x̂_i − x̂)ᵀ).

    ``p (..., H)``, ``x (..., H, n)``, ``P (..., H, n, n)``; dead hypotheses carry p = 0.
    """
    xf = np.einsum("...h,...hi->...i", p, x)
    d = x - xf[..., None, :]
    Pf = np.einsum("...h,...hij->...ij", p, P + d[..., :, None] * d[..., None, :])
    return xf, Pf


# ---------------------------------------------------------------------------------------------
# one tick of one fusion replica on plain floats: numpy's per-call overhead is most of the cost
# of these functions on a bank of a few hypotheses (docs/benchmarks.md, "Cheap messages")


def _normalize_floats(logw: Sequence[float], alive: Sequence[bool]) -> list[float]:
    """:func:`normalize_log` of one row: log w_i − logsumexp_{j∈A} log w_j, −inf outside A."""
    live = [w for w, a in zip(logw, alive, strict=True) if a and w != _NEG_INF]
    if not live:
        return [_NEG_INF] * len(logw)
    peak = max(live)
    lse = peak + math.log(sum(math.exp(w - peak) for w in live))
    return [w - lse if a and w != _NEG_INF else _NEG_INF
            for w, a in zip(logw, alive, strict=True)]


def _floor_floats(logp: list[float], floor: float, alive: Sequence[bool]) -> list[float]:
    """:func:`apply_floor` of one row: max(p, ε) over A, renormalized."""
    if floor <= 0.0:
        return logp
    p = [max(math.exp(v), floor) if a else 0.0 for v, a in zip(logp, alive, strict=True)]
    total = sum(p)
    if total <= 0.0:
        return [_NEG_INF] * len(p)
    return [math.log(v / total) if v > 0.0 else _NEG_INF for v in p]


def _markov_floats(logp: Sequence[float], s: float) -> list[float]:
    """:func:`markov_prior` of one row: p⁻_i = (1 − s) p_i + s/(n − 1) Σ_{j≠i} p_j."""
    n = len(logp)
    if s <= 0.0 or n < 2:
        return list(logp)
    stay, move = math.log1p(-s), math.log(s / (n - 1))
    out = []
    for i in range(n):
        terms = [v + (stay if j == i else move) for j, v in enumerate(logp) if v != _NEG_INF]
        if not terms:
            out.append(_NEG_INF)
            continue
        peak = max(terms)
        out.append(peak + math.log(sum(math.exp(t - peak) for t in terms)))
    return out


def posterior_update_floats(logp_prev: Sequence[float], loglik: Sequence[float], *,
                            floor: float, switch_probability: float, alive: Sequence[bool],
                            held: Sequence[bool]) -> list[float]:
    """:func:`posterior_update` of one replica's bank on plain floats (eq. 6, the Markov prior,
    the held hypotheses, the floor), to rounding the same: the numpy path pays its per-call
    overhead a dozen times a tick on a few values."""
    prior = _markov_floats(logp_prev, switch_probability)
    a = [p + ll for p, ll in zip(prior, loglik, strict=True)]
    held = [h and not al for h, al in zip(held, alive, strict=True)]
    if not any(held):
        return _floor_floats(_normalize_floats(a, alive), floor, alive)
    live_prior = [p for p, al in zip(prior, alive, strict=True) if al and p != _NEG_INF]
    if live_prior:
        peak = max(live_prior)
        mass_alive = peak + math.log(sum(math.exp(p - peak) for p in live_prior))
    else:
        mass_alive = _NEG_INF
    tracked = [al or h for al, h in zip(alive, held, strict=True)]
    norm = _normalize_floats(a, alive)
    out = [n + mass_alive if al else (p if h else _NEG_INF)
           for n, p, al, h in zip(norm, prior, alive, held, strict=True)]
    return _floor_floats(_normalize_floats(out, tracked), floor, tracked)


def fuse_floats(logp: Sequence[float], alive: Sequence[bool], u: Sequence[float],
                x: Sequence[Sequence[float]], P: Sequence[Sequence[Sequence[float]]]
                ) -> tuple[list[float], float, list[float], list[list[float]]]:
    """The control and estimate of one tick over the hypotheses in ``alive`` (eq. 5;
    :func:`fuse_control`, :func:`fuse_estimate`) on plain floats: ``(p, u, x̂, P)`` with p the
    posterior renormalized over ``alive`` (0 elsewhere), P symmetrized (½(P + Pᵀ))."""
    p = [math.exp(v) if v != _NEG_INF else 0.0 for v in _normalize_floats(logp, alive)]
    live = [(p[i], u[i], x[i], P[i]) for i, a in enumerate(alive) if a]
    n = len(live[0][2]) if live else 0
    u_f = sum(pi * ui for pi, ui, _, _ in live)
    xf = [sum(pi * xi[r] for pi, _, xi, _ in live) for r in range(n)]
    Pf = [[0.0] * n for _ in range(n)]
    for pi, _, xi, Pi in live:
        d = [xi[r] - xf[r] for r in range(n)]
        for r in range(n):
            row, dr, out = Pi[r], pi * d[r], Pf[r]
            for c in range(r, n):  # the upper triangle of ½(P_i + P_iᵀ) + d dᵀ
                out[c] += pi * 0.5 * (row[c] + Pi[c][r]) + dr * d[c]
    for r in range(n):
        for c in range(r):
            Pf[r][c] = Pf[c][r]
    return p, u_f, xf, Pf
