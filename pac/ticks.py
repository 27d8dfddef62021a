"""Tick discipline: the plant is the loop's only clock (docs/protocol.md, "Ticks").

Every service follows the tick of the plant's measurements. The next tick, or a small gap
ahead (a lost measurement, a stall), is taken at once. Anything else — a jump further ahead, or
a tick behind the one it holds — starts a *candidate* timeline that is adopted only when the
next measurement continues from it: one isolated forged, replayed or far-future measurement
moves nothing, while a real restart of the plant's clock (a partition healed after a long
cut, a fresh process joining a running loop) costs one tick. Pure logic, no I/O.
"""

from __future__ import annotations

from typing import Final

#: A measurement at most this many ticks ahead of the clock is taken at once (5 s at dt =
#: 0.1 s: lost measurements, a stalled process); further ahead needs a confirmation.
MAX_GAP: Final = 50


class TickClock:
    """The loop's current tick as the plant's measurements tell it.

    ``k`` is None until the first tick is adopted. A fresh clock takes ticks 0 … MAX_GAP − 1 at
    once (a loop starts at 0); any other first tick needs a confirmation like a jump.
    """

    def __init__(self, max_gap: int = MAX_GAP) -> None:
        self.max_gap = max_gap
        self.k: int | None = None
        self.candidate: int | None = None
        self.unconfirmed = 0  # measurements ignored because nothing continued from them

    def _continues(self, base: int, k: int) -> bool:
        return base < k <= base + self.max_gap

    def observe(self, k: int) -> bool:
        """True if tick ``k`` is now the loop's current tick (it continues from the clock, or
        it confirms a candidate). A stale or duplicate tick returns False and changes nothing;
        an unconfirmed one becomes the candidate (and is counted in :attr:`unconfirmed`)."""
        base = -1 if self.k is None else self.k
        if self._continues(base, k):
            self.k, self.candidate = k, None
            return True
        if self.k is not None and self.k - self.max_gap <= k <= self.k:
            return False  # a duplicate or a late copy of a recent tick
        if self.candidate is not None and self._continues(self.candidate, k):
            self.k, self.candidate = k, None  # confirmed: the plant's clock moved there
            return True
        self.candidate = k
        self.unconfirmed += 1
        return False
