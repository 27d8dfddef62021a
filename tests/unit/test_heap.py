"""The services' start-up heap is out of the loop's garbage collections (``pac.runtime
.freeze_heap``; docs/benchmarks.md, "10 Hz with 64 and 128 workers": a full collection of a
replica's start-up heap stops its zenoh callbacks for longer than fusion's deadline).

Reference: CPython's ``gc.freeze`` (objects frozen are never collected nor scanned), and the
services' ``main`` on the in-memory bus."""

from __future__ import annotations

import gc
import threading

import messages
import pytest
from memory_services import service_mains

from pac import wire
from pac.bus import MemoryNetwork
from pac.core import scenario
from pac.runtime import freeze_heap, plant_token_key

SC = scenario.load("sim1").with_duration(0.3)
RUN, EPOCH = "r-heap", 3
TIMEOUT = 30.0  # bound on every wait [s]


def test_freeze_heap_takes_every_object_out_of_the_collections() -> None:
    held = [[i] for i in range(1000)]  # start-up objects: tracked containers
    try:
        freeze_heap()
        assert gc.get_freeze_count() >= len(held)
        assert all(gc.is_tracked(x) for x in held)
        assert not any(x is held for x in gc.get_objects())  # a collection no longer sees it
    finally:
        gc.unfreeze()


@pytest.mark.parametrize(("role", "output"), [
    ("worker", wire.worker_report_key(wire.DEFAULT_VEHICLE, "j1")),
    ("fusion", wire.fusion_control_key(wire.DEFAULT_VEHICLE, "a")),
])
def test_a_service_freezes_its_heap_before_its_first_tick(
        role: str, output: str, monkeypatch: pytest.MonkeyPatch) -> None:
    events: list[str] = []
    frozen, answered = threading.Event(), threading.Event()

    def freeze() -> None:  # the test process's own heap stays as it is
        events.append("freeze")
        frozen.set()

    monkeypatch.setattr(gc, "freeze", freeze)
    net = MemoryNetwork()
    stop = threading.Event()
    with net.bus() as plant:
        plant.declare_token(plant_token_key(wire.DEFAULT_VEHICLE))

        def on_output(_key: str, _payload: bytes) -> None:
            events.append("output")
            answered.set()

        plant.subscribe(output, on_output)
        service = threading.Thread(target=service_mains(net, SC, RUN)[role], args=(stop,))
        service.start()
        try:
            assert frozen.wait(TIMEOUT), f"the {role} did not freeze its heap"
            assert plant.wait_for_subscribers(wire.measurement_key(), TIMEOUT)
            plant.publish(wire.measurement_key(), messages.measurement(
                0, run=RUN, epoch=EPOCH, z=0.0, psi_cmd=0.0))
            assert answered.wait(TIMEOUT), f"the {role} did not answer tick 0"
            assert events[0] == "freeze" and events.count("freeze") == 1
        finally:
            stop.set()
            service.join(TIMEOUT)
