"""Replica agreement and the vote of the plant (docs/protocol.md §3, "Which control is applied").

Fusion replicas that fuse the same reports from the same state compute the same control: in
lockstep they are bit-identical; after a replica re-adopted a peer's state (its posterior
passes through exp and log: docs/protocol.md §8.1, "Replica re-adoption") they differ by
rounding, far below :data:`AGREE_RTOL`. Two controls *agree* when their fallback flags are
equal and their u differ by at most ``AGREE_RTOL · max(1 V, |u₁|, |u₂|)``. In real time two
replicas agree when they fused the same reports; one that closed a tick without a report that
the other had generally does not, and is then counted as disagreeing.

With three or more replicas the plant applies a control only once a majority of the run's
replicas (:func:`quorum`: 2 of 3) sent controls for the tick that agree with it, so one lying
replica is outvoted; with one or two it applies the first valid control, as a hot standby.
Pure functions, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

#: Two controls agree when their u differ by at most this, relative to max(1 V, |u₁|, |u₂|).
AGREE_RTOL: Final = 1e-9

#: The fewest replicas whose controls are voted on; below it the first valid control wins.
VOTE_FROM: Final = 3


def agree(u1: float, fallback1: bool, u2: float, fallback2: bool) -> bool:
    """Whether two controls for one tick agree (module docstring)."""
    return fallback1 == fallback2 and abs(u1 - u2) <= AGREE_RTOL * max(1.0, abs(u1), abs(u2))


def quorum(replicas: int) -> int:
    """How many agreeing controls of a tick the plant needs before it applies one: a strict
    majority of the run's ``replicas`` from :data:`VOTE_FROM` on, else 1 (the first valid)."""
    if replicas < 1:
        raise ValueError(f"replicas: expected >= 1, got {replicas}")
    return replicas // 2 + 1 if replicas >= VOTE_FROM else 1


def elected(controls: Sequence[tuple[float, bool]], need: int) -> int | None:
    """The index of the first control (in arrival order) that at least ``need`` of
    ``controls`` (itself included), each one replica's (u, fallback) for one tick, agree with;
    None if there is none yet."""
    for i, (u, fb) in enumerate(controls):
        if sum(agree(u, fb, v, gb) for v, gb in controls) >= need:
            return i
    return None
