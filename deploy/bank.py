"""Starting and retiring workers on a moving bank's decisions (docs/protocol.md §6.9).

The fusion replicas decide the moves (``pac.core.moving``) and publish them in their Bank
messages; whoever supervises workers follows those keys and acts: ``pac run`` for its one
host, ``pac launch`` on every host of a manifest. A Bank is a claim that anyone on a plain
mesh can make: a move is acted on only once :class:`pac.core.moving.MoveVerifier` has
verified it on the replicas' published posteriors (docs/security.md, "Forged bank moves").
It is acted on by the supervisor that runs the retired worker — its host has the slot the
move frees — once per newcomer: it starts the newcomer there (a ready spare takes it at
once, told its id, θ and join tick; else a fresh ``pac worker --id m<n> --theta J=…,C=…
--join-tick K``) and retires the retired worker
(SIGTERM by its pid, SIGKILL after :data:`RETIRE_TIMEOUT`; never restarted) once the
posterior of the move's tick confirms it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from pac import wire
from pac.core import moving
from pac.core.scenario import Scenario
from pac.deploy.supervisor import ProcessSpec, Supervisor

log = logging.getLogger("pac.deploy")

#: SIGKILL a retired worker still up this long after its SIGTERM [s].
RETIRE_TIMEOUT = 5.0

#: Bank and control payloads queued between two :meth:`BankFollower.follow` calls; more are
#: dropped (a flood; the replicas repeat their Bank every 10 ticks).
MAX_QUEUED = 4096

#: Builds the process of a newcomer: (its id and θ, its join tick k + 1, the index of the slot
#: it takes) → spec.
NewcomerSpec = Callable[[wire.BankSlot, int, int], ProcessSpec]


class BankFollower:
    """Follows the run's Bank and control keys and acts on each verified move once (see the
    module docstring).

    :meth:`on_bank` and :meth:`on_control` are the zenoh callbacks (they only append);
    :meth:`follow`, called from the supervising thread, decodes what arrived and hands it to
    a :class:`pac.core.moving.MoveVerifier` (the rule replayed on the posteriors each replica
    publishes in its controls, docs/security.md "Forged bank moves"), then acts on its
    verdicts: ``start`` starts the newcomer, ``confirm`` retires the retired worker, ``undo``
    stops the newcomer again. A move is acted on here only if this supervisor runs the
    retired worker. Nothing a Bank says makes it raise: every refusal is counted in
    :attr:`refused` by reason (the wire's rejections too) and logged once per reason.
    ``moves`` holds what this follower did per newcomer id (the conventions' move entry plus
    pids and the start time)."""

    def __init__(self, scenario: Scenario, run_id: str, fusion_ids: list[str],
                 supervisor: Supervisor, newcomer: NewcomerSpec) -> None:
        self.scenario, self.run_id, self.fusion_ids = scenario, run_id, fusion_ids
        self.supervisor, self.newcomer = supervisor, newcomer
        self.bounds = wire.Bounds.for_scenario(scenario)
        self.parameters = scenario.model.parameters
        # a move's entry names θ's parameters but for the paper's (J, C) (Slot.entry)
        self.entry_parameters = None if not math.isnan(scenario.J_nominal) else self.parameters
        self.verifier = moving.MoveVerifier(scenario.hypotheses, scenario.bank, scenario.dt,
                                            fusion_ids)
        self.rejects = wire.RejectCounter()
        self.moves: dict[str, dict[str, Any]] = {}
        self._banks: list[tuple[str, bytes]] = []
        self._controls: list[tuple[str, bytes]] = []
        self._logged: set[str] = set()
        self._lock = threading.Lock()

    def on_bank(self, key: str, payload: bytes) -> None:  # zenoh thread: no bus calls
        with self._lock:
            if len(self._banks) < MAX_QUEUED:
                self._banks.append((key, bytes(payload)))

    def on_control(self, key: str, payload: bytes) -> None:  # zenoh thread: no bus calls
        with self._lock:
            if len(self._controls) < MAX_QUEUED:
                self._controls.append((key, bytes(payload)))

    @property
    def refused(self) -> dict[str, int]:
        """Refused Banks and moves by reason: the wire's (``mismatch``, ``admission``, ...)
        and the verifier's (``id``, ``slot``, ``rate``, ``rule``, ``unverified``)."""
        return {**self.rejects.snapshot(), **self.verifier.refused}

    def follow(self) -> None:
        with self._lock:
            banks, self._banks = self._banks, []
            controls, self._controls = self._controls, []
        run, bounds, fids = self.run_id, self.bounds, self.fusion_ids
        for key, payload in controls:
            c = wire.try_decode_replica(wire.decode_fusion_control, key, payload, None, run=run,
                                        bounds=bounds, replicas=fids)
            if c is not None and not c.fallback:
                self.verifier.posterior(c.fid, c.k, c.posterior)
        self._act()
        for key, payload in banks:
            b = wire.try_decode_replica(wire.decode_bank, key, payload, self.rejects, run=run,
                                        bounds=bounds, replicas=fids)
            if b is not None and b.move is not None:
                refusal = self.verifier.claim(b.fid, wire.core_move(b.move, self.parameters))
                if refusal is not None:
                    self._log_refusal(refusal, b)
            self._act()
        for reason in self.rejects.snapshot():
            self._log_refusal(reason, None)

    def _act(self) -> None:
        before = dict(self.verifier.refused)
        for action, move in self.verifier.step():
            ours = f"worker-{move.retired.id}" in self.supervisor.names()
            if ours or move.added.id in self.moves:  # this host runs the slot
                {"start": self._start, "confirm": self._confirm, "undo": self._undo}[action](move)
        for reason, n in self.verifier.refused.items():
            if n > before.get(reason, 0):
                self._log_refusal(reason, None)

    def _log_refusal(self, reason: str, bank: wire.Bank | None) -> None:
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("bank: a move refused (%s)%s; further refusals are counted, not logged",
                        reason, "" if bank is None else f": {bank.move} from {bank.fid!r}")

    def _start(self, move: moving.Move) -> None:
        added = move.added
        t0 = time.monotonic()
        try:
            pid = self.supervisor.add(self.newcomer(wire.bank_slot(added, self.parameters),
                                                    move.k + 1, move.index))
        except ValueError as exc:  # a process of that name exists: nothing started
            log.warning("bank move of tick %d: %s not started: %s", move.k, added.id, exc)
            return
        self.moves[added.id] = {
            "run": 0, "k": move.k, "t_s": move.k * self.scenario.dt, "kind": move.kind,
            "index": move.index, "added": added.entry(self.entry_parameters),
            "retired": move.retired.entry(self.entry_parameters),
            "pid": pid, "retired_pid": None, "started_s": time.monotonic() - t0}
        log.info("bank move of tick %d: %s (%s) started as pid %s in %.3f s", move.k, added.id,
                 ", ".join(f"{p}={v:g}" for p, v in zip(self.parameters, added.theta,
                                                       strict=True)),
                 pid, time.monotonic() - t0)

    def _confirm(self, move: moving.Move) -> None:
        old = self.supervisor.retire(f"worker-{move.retired.id}", RETIRE_TIMEOUT)
        if move.added.id in self.moves:
            self.moves[move.added.id]["retired_pid"] = old
        log.info("bank move of tick %d confirmed: %s (pid %s) retired", move.k,
                 move.retired.id, old)

    def _undo(self, move: moving.Move) -> None:
        pid = self.supervisor.retire(f"worker-{move.added.id}", RETIRE_TIMEOUT)
        self.moves.pop(move.added.id, None)
        log.warning("bank move of tick %d refuted by the posterior of its tick: newcomer %s "
                    "(pid %s) stopped, %s kept", move.k, move.added.id, pid, move.retired.id)
