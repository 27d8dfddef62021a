"""Whether the run's fusion replicas hear a worker, judged from what they publish
(docs/protocol.md §7, "An unheard worker"; docs/architecture.md §7).

A worker cannot see its links, but it sees who names it:

- before tick 0, each probe of the plant lists the bank's workers that a replica which
  answered the plant does not hear yet (``Probe.unheard``, from the replicas' ``Ready.heard``);
- while the loop runs, each replica's control lists the workers it fused
  (``FusionControl.alive``).

The worker is *unheard* when, for ``window_s`` of its own speaking, the probes kept listing
it, or no replica named it in any control while it published at least :data:`MIN_REPORTS`
reports of measurements that applied a new control (so the plant hears some replica), or a
replica whose controls it hears kept publishing them without it for the window (a gap of
:data:`LOOP_WAIT_S` between two reports, the loop waiting, starts the window afresh). Then
it re-opens its session (new links, a new gossip round), and after each re-open that did
not help it waits twice as long before the next (at most :data:`MAX_DOUBLINGS` doublings), so
a replica that really is gone, or a loop stopped by someone else, costs a few re-opens, not a
storm. A worker whose own loop stalled (SIGSTOP, a
starved machine) judges only what it sent after the stall.

What it cannot tell apart, and so leaves alone while the loop runs: a replica it hears
nothing from at all may be dead or unlinked from it; the other replica naming it keeps it in
the applied controls.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Final

#: How long a worker goes unnamed while it speaks before it re-opens its session [s]: with the
#: loop's turns of at most 0.1 s it is noticed within 2 s (docs/protocol.md §7).
UNHEARD_S: Final = 1.5
#: Reports a worker must have published unnamed, besides the time: one report and then
#: silence is a loop that stopped (the plant gone), not a worker unheard.
MIN_REPORTS: Final = 2
#: A gap this long between two reports is the loop waiting, not the replicas deaf [s]: above
#: the lockstep plant's deadline (2 s), below a moving bank's lockstep hold (docs/protocol.md
#: §6.9), whose control may come after the next measurement.
LOOP_WAIT_S: Final = 2.5
#: A gap this long between two turns of the worker's loop is a stall [s]: what was sent
#: before it is not held against the replicas (above a hand-off's query, 3 × 0.25 s).
STALL_S: Final = 1.0
#: At most this many doublings of the window after re-opens that did not help.
MAX_DOUBLINGS: Final = 3

ANY: Final = ""  # the key of "any replica" in :attr:`Hearing.unnamed_since`


@dataclass
class Hearing:
    """The evidence of one worker's hearing; every method takes the monotonic time ``now``."""

    wid: str
    window_s: float = UNHEARD_S
    #: per replica (and :data:`ANY`): the time of its oldest report that replica has not named
    unnamed_since: dict[str, float] = field(default_factory=dict)
    reports: dict[str, int] = field(default_factory=dict)  # reports sent since then
    heard_at: dict[str, float] = field(default_factory=dict)  # the replica's latest control
    #: per replica: its first control without this worker since it last named it (or since
    #: it was silent)
    deaf_since: dict[str, float] = field(default_factory=dict)
    probed_unheard_since: float | None = None  # the first probe in a row listing it
    reopens: int = 0  # re-opens in a row that did not help
    last_turn: float | None = None
    last_report: float | None = None

    @property
    def wait_s(self) -> float:
        return self.window_s * 2 ** min(self.reopens, MAX_DOUBLINGS)

    def turn(self, now: float) -> None:
        """One turn of the worker's loop; after a stall, start judging afresh."""
        if self.last_turn is not None and now - self.last_turn > STALL_S:
            self.forget()
        self.last_turn = now

    def forget(self) -> None:
        self.unnamed_since.clear()
        self.reports.clear()
        self.deaf_since.clear()
        self.probed_unheard_since = None

    def probed(self, unheard: tuple[str, ...], now: float) -> None:
        """A probe of the plant, listing the workers some replica does not hear."""
        if self.wid not in unheard:
            self.probed_unheard_since = None
            self.reopens = 0
        elif self.probed_unheard_since is None:
            self.probed_unheard_since = now

    def reported(self, now: float, controlled: bool) -> None:
        """This worker published a report (judged by each replica it hears controls from);
        ``controlled``: its measurement applied a new control, so some replica is heard by
        the plant. Only such reports count against "no replica": with every replica stopped
        the plant holds its control, and no worker is heard, whatever its links."""
        self.probed_unheard_since = None  # the loop runs: the controls are the witnesses now
        if self.last_report is not None and now - self.last_report > LOOP_WAIT_S:
            self.forget()
        self.last_report = now
        for fid in (ANY, *self.heard_at) if controlled else self.heard_at:
            self.unnamed_since.setdefault(fid, now)
            self.reports[fid] = self.reports.get(fid, 0) + 1

    def control(self, fid: str, alive: Collection[str], now: float) -> None:
        """A control of replica ``fid``, fusing the workers ``alive``. A replica silent for
        :data:`LOOP_WAIT_S` (stopped, or back from a stall with its links still coming back)
        starts its window afresh: only its controls without this worker count against it."""
        silent = now - self.heard_at.get(fid, now) > LOOP_WAIT_S
        self.heard_at[fid] = now
        if self.wid in alive:
            for key in (fid, ANY):
                self.unnamed_since.pop(key, None)
                self.reports.pop(key, None)
            self.deaf_since.pop(fid, None)
            if not self.unnamed_since:
                self.reopens = 0
        elif silent or fid not in self.deaf_since:
            self.deaf_since[fid] = now

    def unheard(self, now: float) -> str | None:
        """Why this worker is unheard (for the log), or None while it is heard."""
        wait = self.wait_s
        since = self.probed_unheard_since
        if since is not None and now - since >= wait:
            return (f"the plant's probes have listed it as unheard by a replica for "
                    f"{now - since:.1f} s")

        def late(fid: str) -> bool:
            t = self.unnamed_since.get(fid)
            return t is not None and now - t >= wait and self.reports.get(fid, 0) >= MIN_REPORTS

        if late(ANY):
            return (f"no replica has fused its last {self.reports[ANY]} reports "
                    f"({now - self.unnamed_since[ANY]:.1f} s)")
        deaf = sorted(f for f in self.unnamed_since if f != ANY and late(f)
                      and now - self.deaf_since.get(f, now) >= wait)
        if deaf:
            return (f"fusion {', '.join(deaf)} fused without its last "
                    f"{min(self.reports[f] for f in deaf)} reports "
                    f"({max(now - self.unnamed_since[f] for f in deaf):.1f} s)")
        return None

    def reopened(self) -> None:
        """The session was re-opened: judge it afresh, over a longer window if this one
        does not help either."""
        self.forget()
        self.heard_at.clear()
        self.reopens += 1
