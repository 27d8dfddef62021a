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
vec3 = st.tuples(finite, finite, finite)


@st.composite
def covariances(draw: st.DrawFn) -> tuple[tuple[float, ...], ...]:
    """A symmetric 3 × 3 matrix of finite floats."""
    d = [abs(draw(finite)) for _ in range(3)]
    a, b, c = draw(finite), draw(finite), draw(finite)
    return ((d[0], a, b), (a, d[1], c), (b, c, d[2]))


@st.composite
def posteriors(draw: st.DrawFn) -> dict[str, float]:
    """Up to 8 ids with weights summing to 1."""
    keys = draw(st.lists(ids, unique=True, max_size=8))
    weights = [draw(st.floats(0.01, 1.0)) for _ in keys]
    total = math.fsum(weights)
    return {k: w / total for k, w in zip(keys, weights, strict=True)}
