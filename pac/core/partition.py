"""Lainiotis partitioning: posterior over hypotheses (eq. 6) and the fused control (eq. 5).

All in the log domain, batched over leading axes, hypotheses on the last axis. ``alive`` masks
select the hypotheses A(k) that reported for a tick; the others carry no probability (−inf) and
are left out of the normalization, so the fusion renormalizes over whoever is alive.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pac.core import Array

BoolArray = NDArray[np.bool_]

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
