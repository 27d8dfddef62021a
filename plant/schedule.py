"""The operator's heading schedule at the plant (docs/protocol.md §6.6).

A heading command applies from its tick ``k`` (from the plant's current tick if it has none or
``k`` is past). The schedule keeps one slot per tick, and only for ticks at most ``horizon``
ticks after the plant's current one: a command further ahead is refused (``tick``), a command
for a slot already taken replaces it, and every slot whose tick has come is freed when it is
applied. So the schedule never holds more than ``horizon + 1`` slots, and no flood of
far-future commands can leave a real command without a slot.
"""

from __future__ import annotations

from typing import Final

from pac import wire

#: How far ahead of the plant's tick a heading command may be scheduled [ticks]: 60 s at the
#: bundled scenarios' dt of 0.1 s.
HORIZON_TICKS: Final = 600


class HeadingSchedule:
    """Heading commands [deg] by the tick they apply from, within ``horizon`` ticks."""

    def __init__(self, horizon: int = HORIZON_TICKS) -> None:
        if horizon < 0:
            raise ValueError(f"horizon: expected >= 0 ticks, got {horizon}")
        self.horizon = horizon
        self._slots: dict[int, float] = {}

    def __len__(self) -> int:
        return len(self._slots)

    def add(self, psi: float, k: int | None, now: int) -> int:
        """Schedule ``psi`` from tick ``k`` (``now`` if None or past); the tick it takes.
        Raises :class:`wire.WireError` (``tick``) if ``k`` is beyond the horizon."""
        at = now if k is None else max(k, now)
        if at - now > self.horizon:
            raise wire.WireError(
                f"HeadingCommand.k: {k} is more than {self.horizon} ticks after the plant's "
                f"tick {now}", field="HeadingCommand.k", reason=wire.RejectReason.TICK)
        self._slots[at] = psi
        return at

    def take_due(self, now: int) -> float | None:
        """The command in force from tick ``now`` if any has come due (of several, the one of
        the latest tick), freeing every slot up to ``now``; None if none has."""
        due = [j for j in self._slots if j <= now]
        if not due:
            return None
        psi = self._slots[max(due)]
        for j in due:
            del self._slots[j]
        return psi
