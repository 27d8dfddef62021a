"""The contract of summary.json: docs/summary.schema.json and docs/outputs.md.

Real summaries are validated against the schema here (the engine's, as `pac simulate` writes
it) and in tests/unit/test_outputs.py (a recording's) and tests/system/test_distributed.py
(a lockstep distributed run's). Reference for the names: docs/outputs.md's conventions (units
in the key names, no dots).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from conftest import SUMMARY_SCHEMA, assert_valid_summary

from pac.core import scenario
from pac.engine import outputs
from pac.engine.simulate import simulate

OUTPUTS_DOC = SUMMARY_SCHEMA.with_name("outputs.md")
SUFFIX_UNITS = {"_s": "[s]", "_deg": "[deg]", "_deg2": "[deg²]", "_V": "[V]"}
#: Keys with a unit that keep a name without its suffix, the unit documented instead.
UNIT_DOCUMENTED = {"J", "C", "J_true", "C_true", "sent_monotonic"}


def schema() -> dict[str, Any]:
    out: dict[str, Any] = json.loads(SUMMARY_SCHEMA.read_text())
    return out


def properties(node: Any) -> Iterator[tuple[str, dict[str, Any]]]:
    """Every (name, subschema) of every ``properties`` in the schema, at any depth."""
    if isinstance(node, dict):
        yield from node.get("properties", {}).items()
        for v in node.values():
            yield from properties(v)
    elif isinstance(node, list):
        for v in node:
            yield from properties(v)


def keys(obj: Any) -> Iterator[str]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k
            yield from keys(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from keys(v)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """summary.json as `pac simulate sim2 --mc 2 --duration 35` writes it (both segments)."""
    out = tmp_path_factory.mktemp("run")
    sim = simulate(scenario.load("sim2", duration=35.0), mc=2, seed=1)
    outputs.write(out, sim.arrays, sim.summary)
    summary: dict[str, Any] = json.loads((Path(out) / "summary.json").read_text())
    return summary


def test_the_schema_is_a_valid_json_schema() -> None:
    jsonschema.Draft202012Validator.check_schema(schema())


def test_an_engine_summary_is_valid(written: dict[str, Any]) -> None:
    assert_valid_summary(written)
    assert set(written["cost"]) == {"adaptive", "known_J", "nominal_J0",
                                    "adaptive_over_known_J", "nominal_J0_over_known_J"}


def test_an_engine_summary_without_the_comparison_is_valid() -> None:
    sim = simulate(scenario.load("sim1", duration=3.0), mc=1, seed=0, compare=False)
    assert set(sim.summary["cost"]) == {"adaptive"}
    assert_valid_summary(sim.summary)


def test_summary_keys_have_no_dots(written: dict[str, Any]) -> None:
    assert not [k for k in keys(written) if "." in k]
    assert not [name for name, _ in properties(schema()) if "." in name]


@pytest.mark.parametrize(("path", "old"), [
    (("segments", 0), "time_to_0.9_s"), ((), "dt"), ((), "mse_orientation_mean"),
    (("cost",), "desired"),
])
def test_the_schema_refuses_a_key_it_does_not_define(written: dict[str, Any],
                                                     path: tuple[Any, ...], old: str) -> None:
    bad = json.loads(json.dumps(written))
    node = bad
    for p in path:
        node = node[p]
    node[old] = 1.0
    with pytest.raises(AssertionError, match=re.escape(old)):
        assert_valid_summary(bad)


def test_the_schema_requires_a_distributed_runs_loop(written: dict[str, Any]) -> None:
    with pytest.raises(AssertionError, match="'loop' is a required property"):
        assert_valid_summary({**written, "engine": "distributed", "mc": 1})


def test_units_are_in_the_names_or_documented() -> None:
    """A key of a quantity ending in _s, _deg, _deg2 or _V has that unit (a count of ticks
    keyed by a metric's name is no quantity); a key with a unit and without the suffix is one
    of the documented few (J and C in lb·ft² and lb·ft²/s, as in the paper)."""
    for name, sub in properties(schema()):
        if sub.get("type") == "integer":
            continue
        desc = sub.get("description", "")
        unit = re.match(r"\[([^]]+)\]", desc)
        suffix = next((s for s in SUFFIX_UNITS if name.endswith(s)), None)
        if suffix:
            assert desc.startswith(SUFFIX_UNITS[suffix]), (name, desc)
        elif unit and unit.group(1) != "probability":
            assert name in UNIT_DOCUMENTED, (name, desc)


def test_docs_outputs_names_every_key() -> None:
    doc = OUTPUTS_DOC.read_text()
    missing = sorted({name for name, _ in properties(schema())
                      if not re.search(rf"`{re.escape(name)}`|\"{re.escape(name)}\"", doc)})
    assert not missing, f"docs/outputs.md does not document {missing}"
