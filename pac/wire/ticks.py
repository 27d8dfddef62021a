"""Tick discipline: the plant is the loop's only clock (docs/protocol.md, "Ticks").

Every service follows the tick of the plant's measurements. The next tick is taken at once.
Anything else — a jump ahead, or a tick far behind the one it holds — starts a *candidate*
timeline that is adopted only when the next measurement continues from it (the candidate's
next tick): one isolated forged, replayed or far-future measurement moves nothing, and opens
no tick, while a real jump of the plant's clock as a process sees it (lost measurements, a
partition healed, a fresh process joining a running loop) costs one tick. Duplicates and late
copies of recent ticks are ignored. Each start of the plant draws a random *epoch* that every
measurement carries (and every message answering one): another epoch's measurements are
refused while the held one lives, so a previous run's replayed messages move nothing even
under the same run id. Pure logic, no I/O.
"""

from __future__ import annotations

import math
from typing import Final

from pac.wire.rejects import RejectReason

#: A measurement at most this many ticks behind the clock is a duplicate or a late copy
#: (ignored); further behind it is a candidate like a jump ahead.
MAX_GAP: Final = 50


#: How long the epoch a clock holds must have gone silent before a measurement of another
#: epoch may take over [s]: longer than the plant's lockstep wait for a control (2 s), the
#: longest gap between a live plant's measurements outside tick 0 and a moving bank's hold.
EPOCH_SILENCE_S: Final = 3.0

#: Controls kept per tick as evidence (:meth:`TickClock.heard_control`): two replicas' and a
#: few forgeries beside them.
CONTROLS_PER_TICK: Final = 8


class TickClock:
    """The loop's current epoch and tick as the plant's measurements tell it.

    ``epoch`` and ``k`` are None until the first tick is adopted. A fresh clock takes tick 0
    at once (a loop starts there); any other first tick needs a confirmation like a jump —
    unless ``trust_first`` (an observer attaching to a running loop, which has nothing to
    protect). A measurement of another epoch (another start of the plant) is refused while the
    held epoch is live, i.e. continued within ``silence`` seconds; once it has gone silent
    (the plant died and its supervisor started it again) another epoch is taken as by a fresh
    clock: its tick 0 at once, any other tick once the next measurement of that epoch
    continues from it.
    :attr:`refusal` says why the last measurement was refused (None: taken, or a duplicate).

    **Evidence.** While the held epoch is live, a jump is confirmed only by a *credible*
    measurement: one whose ``u_applied`` is a control a replica published for the tick before
    it (:meth:`heard_control`, as the actuator applies it). The plant applies a control of
    tick k − 1 only if a replica published one, so a real jump carries that evidence (or, if
    no replica published one, the plant's clock stands still until the held epoch goes
    silent, and then the sequence that continues is followed without it); a forger's copies
    of a measurement carry only the control of the tick they copied. So no pair of forged
    measurements moves a live clock, and a clock moved wrongly while silent comes back to the
    plant's sequence by a confirmed jump as soon as it is credible.
    """

    def __init__(self, max_gap: int = MAX_GAP, *, trust_first: bool = False,
                 silence: float = EPOCH_SILENCE_S) -> None:
        self.max_gap = max_gap
        self.trust_first = trust_first
        self.silence = silence
        self.epoch: int | None = None
        self.k: int | None = None
        self.heard_at = -math.inf  # when the held epoch last moved the clock [monotonic s]
        self.candidate: tuple[int, int] | None = None  # (epoch, k)
        self.unconfirmed = 0  # measurements ignored because nothing continued from them
        self.other_epoch = 0  # measurements of another epoch refused while the held one lives
        self.refusal: RejectReason | None = None
        self.incredible = 0  # jumps refused for want of evidence (counted in unconfirmed too)
        self.controls: dict[int, set[float]] = {}  # tick -> controls heard for it (applied)
        self.u_last: float | None = None  # the u_applied of the measurement of tick k
        #: the measurement of tick k showed the plant holding a control: its u_applied was the
        #: one of tick k − 1 and no replica's control of tick k − 1 was heard
        self.holding = False
        self.lapsed = False  # the process did not run for a while (:meth:`lapse`)

    def heard_control(self, k: int, u_applied: float) -> None:
        """A control of tick ``k`` from one of the run's replicas, as the plant applies it
        (saturated by the scenario's actuator limit): evidence for a jump to tick k + 1. Kept
        for ticks within :attr:`max_gap` of the clock, at most :data:`CONTROLS_PER_TICK` per
        tick (a flood of forged controls costs bounded memory)."""
        ref = -1 if self.k is None else self.k
        if not ref - self.max_gap <= k <= ref + self.max_gap:
            return
        got = self.controls.setdefault(k, set())
        if len(got) < CONTROLS_PER_TICK:
            got.add(u_applied)

    def lapse(self) -> None:
        """The process holding this clock did not run for a while (SIGSTOP, a starved
        machine): its clock is as stale as a silent one, whatever it last took, so it follows
        the sequence that continues without evidence — the measurements it missed may carry
        only the control the plant held while no replica answered. The measurements it then
        reads in order still move it one by one; the first jump after them (over what zenoh
        dropped meanwhile) is taken once confirmed, without evidence."""
        self.lapsed = True

    def credible(self, k: int, u_applied: float) -> bool:
        """Whether the measurement of tick ``k`` applied a control heard for tick k − 1, or the
        control the plant holds: the clock's last measurement showed the plant holding (no
        replica answered), none has answered since, and ``u_applied`` is that held control —
        every replica stopped while the plant's clock ran on. A forger's copy of a measurement
        of a loop that runs carries a control its replicas answered, never a held one."""
        if u_applied in self.controls.get(k - 1, ()):
            return True
        return (self.holding and u_applied == self.u_last and self.k is not None
                and not self.controls.get(self.k))

    def start_before(self, k: int, epoch: int | None = None) -> None:
        """Take tick k − 1 as the clock, told by a trusted parent (the supervisor of a moving
        bank's newcomer, which joins at tick k): tick k then continues from it, of ``epoch``
        (None: of the first epoch heard)."""
        self.k, self.candidate, self.epoch = k - 1, None, epoch

    def observe(self, k: int, epoch: int, now: float, u_applied: float | None = None) -> bool:
        """True if tick ``k`` of ``epoch`` is now the loop's current tick (it continues from
        the clock, or it confirms a candidate). A stale or duplicate tick returns False and
        changes nothing; an unconfirmed one becomes the candidate (counted in
        :attr:`unconfirmed`, :attr:`refusal` ``tick``); another epoch's tick while the held
        epoch lives is refused (counted in :attr:`other_epoch`, :attr:`refusal` ``epoch``).
        ``now`` is ``time.monotonic()``; ``u_applied`` the measurement's, the evidence a live
        clock needs for a jump (None: none)."""
        self.refusal = None
        if self.epoch is not None and epoch != self.epoch:
            if now - self.heard_at < self.silence:
                self.other_epoch += 1
                self.refusal = RejectReason.EPOCH
                return False
            if k == 0 or self.candidate == (epoch, k - 1):
                return self._take(k, epoch, now, u_applied)  # a new start, or one confirmed
            self.candidate = (epoch, k)
            self.unconfirmed += 1
            self.refusal = RejectReason.EPOCH
            return False
        if k == (-1 if self.k is None else self.k) + 1 or (self.k is None and self.trust_first):
            return self._take(k, epoch, now, u_applied)
        if self.k is not None and self.k - self.max_gap <= k <= self.k:
            return False  # a duplicate or a late copy of a recent tick
        if self.candidate == (epoch, k - 1):
            if (now - self.heard_at >= self.silence or self.lapsed
                    or (u_applied is not None and self.credible(k, u_applied))):
                self.lapsed = False
                # confirmed: the plant's clock moved there
                return self._take(k, epoch, now, u_applied)
            self.incredible += 1  # continues the candidate, without evidence: a candidate
        self.candidate = (epoch, k)
        self.unconfirmed += 1
        self.refusal = RejectReason.TICK
        return False

    def _take(self, k: int, epoch: int, now: float, u_applied: float | None) -> bool:
        if epoch != self.epoch:
            self.controls.clear()
        self.holding = (u_applied is not None and epoch == self.epoch and self.k is not None
                        and u_applied == self.u_last and not self.controls.get(k - 1)
                        and not self.controls.get(self.k))
        self.u_last = u_applied
        self.k, self.epoch, self.candidate, self.heard_at = k, epoch, None, now
        for old in [j for j in self.controls if not k - self.max_gap <= j <= k + self.max_gap]:
            del self.controls[old]
        return True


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
