"""The end of a run (docs/protocol.md §7, "The end of a run"): workers and fusion replicas
exit on their own when the plant's token goes after the scenario's last tick, and only then.

Reference: the rule itself (``pac.runtime.run_ended``) and the services' ``main`` on the
in-memory bus, whose liveliness is zenoh's (tests/contract)."""

from __future__ import annotations

import threading

import messages
import pytest
from memory_services import service_mains

from pac import wire
from pac.bus import MemoryNetwork
from pac.core import scenario
from pac.runtime import RUN_GONE_S, plant_token_key, run_ended, run_gone

SC = scenario.load("sim1").with_duration(0.3)  # ticks 0, 1, 2
RUN, EPOCH = "r-end", 11
TIMEOUT = 30.0  # bound on every wait [s]


@pytest.mark.parametrize(("up", "last", "ended"), [
    (False, 2, True),     # the token went after the last tick: the end
    (True, 2, False),     # the plant still up (a forever plant ticks on)
    (False, 1, False),    # the plant died mid-run: its supervisor restarts it
    (False, None, False),  # before any tick
    (False, 3, False),    # past the scenario (pac plant --forever) when it died
])
def test_the_run_ends_only_with_the_token_gone_after_the_last_tick(
        up: bool, last: int | None, ended: bool) -> None:
    assert run_ended(up, last, SC.steps) is ended


@pytest.mark.parametrize(("reopened", "seen", "waited", "gone"), [
    (True, False, RUN_GONE_S + 0.1, True),   # re-opened as the run ended: no plant will come
    (True, False, RUN_GONE_S - 0.1, False),  # a restarting plant has that long to come back
    (True, True, RUN_GONE_S + 0.1, False),   # the plant was seen: its token's end decides
    (False, False, 1e6, False),              # a first session waits for its plant for good
])
def test_a_reopened_session_without_a_plant_takes_the_run_as_over(
        reopened: bool, seen: bool, waited: float, gone: bool) -> None:
    assert run_gone(reopened, seen, waited) is gone


def measurement(k: int) -> bytes:
    """Measurement k: z = 0.1 k, ψ_cmd = 0."""
    return messages.measurement(k, run=RUN, epoch=EPOCH, z=0.1 * k, psi_cmd=0.0)


@pytest.mark.parametrize("role", ["worker", "fusion"])
def test_a_service_exits_by_itself_when_the_plant_ends_the_run(role: str) -> None:
    net = MemoryNetwork()
    stop = threading.Event()
    codes: list[int] = []
    with net.bus() as plant:
        token = plant.declare_token(plant_token_key(wire.DEFAULT_VEHICLE))
        main = service_mains(net, SC, RUN)[role]
        service = threading.Thread(target=lambda: codes.append(main(stop)))
        service.start()
        try:
            assert plant.wait_for_subscribers(wire.measurement_key(), TIMEOUT)
            for k in range(SC.steps):
                plant.publish(wire.measurement_key(), measurement(k))
            token.close()  # the plant's session ends with its run
            service.join(TIMEOUT)
            assert not service.is_alive(), f"the {role} did not end with the run"
            assert codes == [0]
        finally:
            stop.set()
            service.join(TIMEOUT)
