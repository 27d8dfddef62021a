"""The plant's heading schedule (``pac.plant.schedule``, docs/protocol.md §6.6): a horizon, one
slot per tick, slots freed when due; and the plant taking a real command after a flood of
far-future ones (docs/security.md's schedule attack, 10, on the in-memory bus)."""

from __future__ import annotations

import pytest

from pac import wire
from pac.bus import MemoryNetwork
from pac.core import scenario
from pac.plant.schedule import HeadingSchedule
from pac.plant.service import Plant, PlantConfig
from pac.runtime import LoopRef


def test_a_command_beyond_the_horizon_is_refused_with_its_tick() -> None:
    s = HeadingSchedule(horizon=10)
    assert s.add(5.0, 15, now=5) == 15  # exactly the horizon: taken
    with pytest.raises(wire.WireError, match=r"HeadingCommand.k: 16 is more than 10 ticks "
                                             r"after the plant's tick 5") as exc:
        s.add(6.0, 16, now=5)
    assert exc.value.reason is wire.RejectReason.TICK
    assert len(s) == 1


def test_no_tick_or_a_past_tick_applies_now_and_the_latest_due_wins() -> None:
    s = HeadingSchedule(horizon=10)
    assert s.add(1.0, None, now=7) == 7
    assert s.add(2.0, 3, now=7) == 7  # past: from now, replacing the slot of tick 7
    assert s.add(3.0, 9, now=7) == 9
    assert s.take_due(7) == 2.0
    assert s.take_due(8) is None
    assert s.take_due(12) == 3.0


def test_slots_whose_tick_has_come_are_freed() -> None:
    s = HeadingSchedule(horizon=10)
    for k in range(5, 16):
        s.add(float(k), k, now=5)
    assert len(s) == 11  # one slot per tick of [5, 15]: never more than horizon + 1
    assert s.take_due(9) == 9.0
    assert len(s) == 6
    assert s.take_due(100) == 15.0 and len(s) == 0


def test_the_horizon_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="horizon: expected >= 0 ticks, got -1"):
        HeadingSchedule(horizon=-1)


def test_after_a_flood_of_far_future_commands_a_real_command_is_applied() -> None:
    """66 commands for ticks beyond the horizon (a flood that would fill a 64-slot schedule for
    good, so that later real commands are refused): each refused as ``tick``, none takes a
    slot; then an operator's command for tick 3 is applied at tick 3."""
    sc = scenario.load("sim1", 20.0)
    plant = Plant(PlantConfig(LoopRef(sc, "r1"), commands_per_s=1000.0), MemoryNetwork().bus())
    far = [wire.HeadingCommand(psi_cmd=30.0, k=10**9 - i).encode() for i in range(66)]
    plant.apply_heading_commands(far)
    assert plant.rejects.count(wire.RejectReason.TICK) == 66
    assert len(plant.schedule) == 0 and plant.stats.commands == 0
    plant.apply_heading_commands([wire.HeadingCommand(psi_cmd=-20.0, k=3).encode()])
    assert plant.stats.commands == 1
    veh = plant.vehicle
    for _ in range(3):
        veh.measure()
        veh.apply(0.0)
        plant.apply_heading_commands([])
    assert veh.k == 3 and veh.psi_cmd(3) == -20.0

