"""Hypothesis strategies for protocol fields and messages, shared by test_wire and test_codec."""

from __future__ import annotations

import math

from hypothesis import strategies as st

from pac import wire
from pac.core import checks

ids = st.from_regex(checks.ID_PATTERN, fullmatch=True)
runs = st.from_regex(r"[!-~]{1,24}", fullmatch=True)
finite = st.floats(allow_nan=False, allow_infinity=False)
ticks = st.integers(0, wire.MAX_TICK)
epochs = st.integers(1, wire.MAX_EPOCH)
vec3 = st.tuples(finite, finite, finite)
states = st.lists(finite, min_size=1, max_size=6).map(tuple)
"""A state vector of any model's size (1 to 6 here; the wire takes up to MAX_STATES)."""
measured = finite | st.lists(finite, min_size=2, max_size=4).map(tuple)
"""A Measurement's z: a number (one output) or an array of p outputs."""


@st.composite
def covariances(draw: st.DrawFn, n: int = 3) -> tuple[tuple[float, ...], ...]:
    """A symmetric n × n matrix of finite floats, its diagonal >= 0."""
    P = [[0.0] * n for _ in range(n)]
    for r in range(n):
        P[r][r] = abs(draw(finite))
        for c in range(r + 1, n):
            P[r][c] = P[c][r] = draw(finite)
    return tuple(tuple(row) for row in P)


@st.composite
def estimates(draw: st.DrawFn) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...]]:
    """(x̂, P) of a model of 1 to 6 states: an n-vector and an n × n covariance."""
    n = draw(st.integers(1, 6))
    return tuple(draw(finite) for _ in range(n)), draw(covariances(n))


@st.composite
def posteriors(draw: st.DrawFn) -> dict[str, float]:
    """Up to 8 ids with weights summing to 1."""
    keys = draw(st.lists(ids, unique=True, max_size=8))
    weights = [draw(st.floats(0.01, 1.0)) for _ in keys]
    total = math.fsum(weights)
    return {k: w / total for k, w in zip(keys, weights, strict=True)}


positive = st.floats(min_value=1e-6, max_value=1e12)
parameter_names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,31}", fullmatch=True)
#: θ by name: the paper's (J, C) or 1 to 4 other parameters
thetas = st.one_of(st.fixed_dictionaries({"J": positive, "C": positive}),
                   st.dictionaries(parameter_names, positive, min_size=1, max_size=4))
slots_of = st.builds(wire.BankSlot, id=ids, theta=thetas)


@st.composite
def slot_lists(draw: st.DrawFn) -> tuple[wire.BankSlot, ...]:
    """1 to 8 slots with distinct ids."""
    wids = draw(st.lists(ids, unique=True, min_size=1, max_size=8))
    return tuple(wire.BankSlot(id=w, theta=draw(thetas)) for w in wids)


@st.composite
def bank_snapshots(draw: st.DrawFn) -> wire.BankSnapshot:
    slots = draw(slot_lists())
    return wire.BankSnapshot(slots=slots, leader=draw(st.integers(-1, len(slots) - 1)),
                             streak=draw(st.integers(0, 10**6)),
                             added=draw(st.integers(0, 10**6)))


@st.composite
def banks(draw: st.DrawFn) -> wire.Bank:
    """A Bank message, with or without its last move."""
    snap = draw(bank_snapshots())
    k = draw(st.integers(1, wire.MAX_TICK))
    move = None
    if draw(st.booleans()):
        move = wire.BankMove(k=draw(st.integers(0, k - 1)),
                             kind=draw(st.sampled_from(["extend", "refine"])),
                             index=draw(st.integers(0, len(snap.slots) - 1)),
                             added=draw(slots_of), retired=draw(slots_of))
    return wire.Bank(run=draw(runs), epoch=draw(epochs),
        k=k, fid=draw(ids), slots=snap.slots, leader=snap.leader,
                     streak=snap.streak, added=snap.added, move=move)


@st.composite
def report_batches(draw: st.DrawFn, entries: st.SearchStrategy[float] = finite
                   ) -> wire.WorkerReports:
    """A worker process's batch of 1 to 4 reports of one tick, distinct wids, one model's n
    (``entries``: the values of loglik, u and x)."""
    run, epoch, k = draw(runs), draw(epochs), draw(ticks)
    n = draw(st.integers(1, 4))
    wids = draw(st.lists(ids, unique=True, min_size=1, max_size=4))
    theta = {"J": draw(entries), "C": draw(entries)}
    return wire.WorkerReports(id=wids[0], reports=tuple(
        wire.WorkerReport(run=run, epoch=epoch, k=k, wid=w, theta=theta, loglik=draw(entries),
                          u=draw(entries), x=tuple(draw(entries) for _ in range(n)),
                          P=draw(covariances(n)))
        for w in wids))
