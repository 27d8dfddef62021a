"""Tick discipline: the plant is the loop's only clock (docs/protocol.md, "Ticks").

Every service follows the tick of the plant's measurements. The next tick is taken at once.
Anything else — a jump ahead, or a tick far behind the one it holds — starts a *candidate*
timeline that is adopted only when the next measurement continues from it (the candidate's
next tick): one isolated forged, replayed or far-future measurement moves nothing, and opens
no tick, while a real jump of the plant's clock as a process sees it (lost measurements, a
partition healed, a fresh process joining a running loop) costs one tick. Duplicates and late
copies of recent ticks are ignored. Pure logic, no I/O.
"""

from __future__ import annotations

from typing import Final

#: A measurement at most this many ticks behind the clock is a duplicate or a late copy
#: (ignored); further behind it is a candidate like a jump ahead.
MAX_GAP: Final = 50


class TickClock:
    """The loop's current tick as the plant's measurements tell it.

    ``k`` is None until the first tick is adopted. A fresh clock takes tick 0 at once (a loop
    starts there); any other first tick needs a confirmation like a jump — unless
    ``trust_first`` (an observer attaching to a running loop, which has nothing to protect).
    """

    def __init__(self, max_gap: int = MAX_GAP, *, trust_first: bool = False) -> None:
        self.max_gap = max_gap
        self.trust_first = trust_first
        self.k: int | None = None
        self.candidate: int | None = None
        self.unconfirmed = 0  # measurements ignored because nothing continued from them

    def start_before(self, k: int) -> None:
        """Take tick k − 1 as the clock, told by a trusted parent (the supervisor of a moving
        bank's newcomer, which joins at tick k): tick k then continues from it."""
        self.k, self.candidate = k - 1, None

    def observe(self, k: int) -> bool:
        """True if tick ``k`` is now the loop's current tick (it continues from the clock, or
        it confirms a candidate). A stale or duplicate tick returns False and changes nothing;
        an unconfirmed one becomes the candidate (and is counted in :attr:`unconfirmed`)."""
        if k == (-1 if self.k is None else self.k) + 1 or (self.k is None and self.trust_first):
            self.k, self.candidate = k, None
            return True
        if self.k is not None and self.k - self.max_gap <= k <= self.k:
            return False  # a duplicate or a late copy of a recent tick
        if self.candidate is not None and k == self.candidate + 1:
            self.k, self.candidate = k, None  # confirmed: the plant's clock moved there
            return True
        self.candidate = k
        self.unconfirmed += 1
        return False


#: The fastest the plant's clock can be believed to run [ticks per second of wall time]; a
#: lockstep loop on one machine runs at a few hundred.
MAX_TICK_RATE: Final = 10_000.0


class ProgressClock:
    """The loop's tick as the plant's rate-limited progress samples tell it (``pac run``).

    The samples skip ticks, so a jump is normal; it is believed only as far as the plant could
    have gone since the last one at :data:`MAX_TICK_RATE` (the first one: tick ``< max_gap``),
    so a forged far-future sample moves nothing and a run of forged small ones at most as
    fast as the real loop could. Pure logic: the caller passes ``time.monotonic()``.
    """

    def __init__(self, max_rate: float = MAX_TICK_RATE, max_gap: int = MAX_GAP) -> None:
        self.max_rate, self.max_gap = max_rate, max_gap
        self.k: int | None = None
        self.at = 0.0  # when k was taken [monotonic s]
        self.refused = 0  # samples too far ahead to believe

    def observe(self, k: int, now: float) -> bool:
        """True if tick ``k`` is now the loop's current tick."""
        if self.k is None:
            ok = 0 <= k < self.max_gap
        else:
            ok = self.k < k <= self.k + 1 + (now - self.at) * self.max_rate
        if ok:
            self.k, self.at = k, now
        elif self.k is None or k > self.k:
            self.refused += 1
        return ok
