"""Starting and retiring workers on a moving bank's decisions (docs/protocol.md §6.9).

The fusion replicas decide the moves (``pac.core.moving``) and publish them in their Bank
messages; whoever supervises workers follows those keys and acts: ``pac run`` for its one
host, ``pac launch`` on every host of a manifest. A move is acted on by the supervisor that
runs the retired worker — its host has the slot the move frees — once per newcomer: it starts
the newcomer there (a ready spare takes it at once, told its id, θ and join tick; else a fresh
``pac worker --id m<n> --theta J=…,C=… --join-tick K``) and retires the retired worker
(SIGTERM by its pid, SIGKILL after :data:`RETIRE_TIMEOUT`; never restarted).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from pac import wire
from pac.core.scenario import Scenario
from pac.deploy.supervisor import ProcessSpec, Supervisor

log = logging.getLogger("pac.deploy")

#: SIGKILL a retired worker still up this long after its SIGTERM [s].
RETIRE_TIMEOUT = 5.0

#: Builds the process of a newcomer: (its slot, θ's and id's, its join tick k + 1) → spec.
NewcomerSpec = Callable[[wire.BankSlot, int], ProcessSpec]


class BankFollower:
    """Follows the run's Bank keys and acts on each move once (see the module docstring).

    :meth:`on_bank` is the zenoh callback (it only appends); :meth:`follow`, called from the
    supervising thread, decodes what arrived and acts. ``moves`` holds what this follower did
    per newcomer id (the conventions' move entry plus pids and the start time)."""

    def __init__(self, scenario: Scenario, run_id: str, fusion_ids: list[str],
                 supervisor: Supervisor, newcomer: NewcomerSpec) -> None:
        self.scenario, self.run_id, self.fusion_ids = scenario, run_id, fusion_ids
        self.supervisor, self.newcomer = supervisor, newcomer
        self.bounds = wire.Bounds.for_scenario(scenario)
        self.moves: dict[str, dict[str, Any]] = {}
        self.seen: set[str] = set()  # newcomer ids of every move seen, acted on here or not
        self._payloads: list[bytes] = []
        self._lock = threading.Lock()

    def on_bank(self, key: str, payload: bytes) -> None:  # zenoh thread: no bus calls
        with self._lock:
            self._payloads.append(bytes(payload))

    def follow(self) -> None:
        with self._lock:
            payloads, self._payloads = self._payloads, []
        for payload in payloads:
            b = wire.try_decode(wire.decode_bank, payload, None, run=self.run_id,
                                bounds=self.bounds)
            if b is None or b.fid not in self.fusion_ids or b.move is None:
                continue
            if b.move.added.id not in self.seen:
                self.seen.add(b.move.added.id)
                if f"worker-{b.move.retired.id}" in self.supervisor.names():
                    self.apply(b.move)

    def apply(self, move: wire.BankMove) -> None:
        added, retired = move.added, move.retired
        t0 = time.monotonic()
        pid = self.supervisor.add(self.newcomer(added, move.k + 1))
        old = self.supervisor.retire(f"worker-{retired.id}", RETIRE_TIMEOUT)
        log.info("bank move of tick %d: %s (J=%g, C=%g) started as pid %s in %.3f s; %s "
                 "(pid %s) retired", move.k, added.id, added.J, added.C, pid,
                 time.monotonic() - t0, retired.id, old)
        self.moves[added.id] = {
            "run": 0, "k": move.k, "t_s": move.k * self.scenario.dt, "kind": move.kind,
            "index": move.index, "added": {"id": added.id, "J": added.J, "C": added.C},
            "retired": {"id": retired.id, "J": retired.J, "C": retired.C},
            "pid": pid, "retired_pid": old, "started_s": time.monotonic() - t0}
