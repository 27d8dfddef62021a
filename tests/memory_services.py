"""A worker's and a fusion replica's ``main`` on the in-memory bus, for the unit tests that
run a service's whole life in the test process (its start, its first tick, its end)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from pac.bus import MemoryNetwork
from pac.core.scenario import Scenario
from pac.fusion import service as fusion_service
from pac.fusion.service import FusionConfig
from pac.runtime import LoopRef
from pac.workers import service as worker_service
from pac.workers.service import WorkerConfig

ServiceMain = Callable[[threading.Event], int]


def service_mains(net: MemoryNetwork, sc: Scenario, run: str) -> dict[str, ServiceMain]:
    """``"worker"`` (hypothesis j1) and ``"fusion"`` (replica a, the run's only one) of run
    ``run``, each opening its bus on ``net``; call one with a stop event, it returns its exit
    code."""
    loop = LoopRef(sc, run, fusion_ids=("a",))
    return {
        "worker": lambda stop: worker_service.main(WorkerConfig(loop, "j1"), stop,
                                                   lambda _cfg: net.bus()),
        "fusion": lambda stop: fusion_service.main(FusionConfig(loop, fid="a"), stop,
                                                   lambda _cfg: net.bus()),
    }
