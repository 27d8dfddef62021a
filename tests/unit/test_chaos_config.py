"""The chaos run's configuration (``pac.deploy.chaos.ChaosConfig``): a bad value is refused
naming the field; the default stretches the parsed scenario. No loop runs; the chaos run
itself is tests/system/test_chaos.py."""

from __future__ import annotations

import numpy as np
import pytest

from pac.core import scenario
from pac.deploy import chaos


@pytest.mark.parametrize(("kw", "match"), [
    ({"minutes": 0}, r"'ChaosConfig\.minutes' = 0: must be a finite number > 0"),
    ({"speed": float("nan")}, r"'ChaosConfig\.speed' = nan: must be a finite number > 0"),
    ({"warmup_s": -1.0}, r"'ChaosConfig\.warmup_s' = -1\.0: must be a finite number >= 0"),
    ({"kinds": ()}, r"'ChaosConfig\.kinds' = \(\): must be some of"),
    ({"kinds": ("kill", "melt")},
     r"'ChaosConfig\.kinds\[1\]' = 'melt': must be one of 'kill', 'stop', 'partition'"),
    ({"stop_hold": (0.5, 0.3)}, r"'ChaosConfig\.stop_hold\[1\]' = 0\.3: .* >= 0\.5"),
    ({"stop_hold": (0.03, 1.0)},
     r"'ChaosConfig\.stop_hold' = \(0\.03, 1\.0\): a stop must outlast the fusion deadline"),
    ({"partition_hold": (1.0, 8.0)},
     r"'ChaosConfig\.partition_hold' = \(1\.0, 8\.0\): a partition must outlast the link "
     r"lease \(2\.0 s\)"),
    ({"max_concurrent": 0}, r"'ChaosConfig\.max_concurrent' = 0: must be an integer >= 1"),
    ({"fusion": 1.5}, r"'ChaosConfig\.fusion' = 1\.5: must be an integer >= 1"),
    ({"plant_deadline": 0.02}, r"'ChaosConfig\.plant_deadline' = 0\.02: must be > "
                               r"fusion_deadline \(0\.04\)"),
], ids=["minutes", "nan speed", "warmup", "no kinds", "bad kind", "hold order", "short stop",
        "short partition", "max_concurrent", "fusion", "plant deadline"])
def test_a_bad_chaos_config_is_refused_naming_the_field(kw: dict[str, object],
                                                         match: str) -> None:
    with pytest.raises(chaos.ChaosConfigError, match=match):
        chaos.ChaosConfig(**kw)  # type: ignore[arg-type]


def test_the_default_chaos_config_is_valid_and_stretches_the_parsed_scenario() -> None:
    """The run's scenario is the built-in over minutes · 60 · speed s, the way every duration
    override is applied (Scenario.with_duration): the ±10° square wave keeps switching every
    10 s to the end (sim2 is 90 s long; a chaos minute at 2x is 120 s)."""
    cfg = chaos.ChaosConfig()
    assert cfg.duration_s == 120.0
    sc = scenario.load(cfg.scenario, cfg.duration_s)
    assert sc.steps == 1200 and [t for t, _ in sc.command] == [10.0 * i for i in range(12)]
    k = np.arange(sc.steps)
    np.testing.assert_array_equal(sc.psi_cmd(), np.where((k // 100) % 2 == 0, 10.0, -10.0))
