"""The subset of JSON Schema that Foxglove decodes, as a check: shared by
tests/unit/test_foxglove_channels.py and tests/system/test_foxglove.py.

Reference: Foxglove's JSON Schema parser (foxglove/studio,
packages/mcap-support/src/parseJsonSchema.ts) accepts an object of ``properties``, each of one
``type`` among boolean, string (optionally base64), number, integer, object with properties,
and array of ``items`` of one of those but array; it refuses ``$ref``, ``anyOf`` and ``null``
(a schema it cannot parse leaves its channel undecoded).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def foxglove_decodes(schema: Mapping[str, Any], path: str = "$") -> None:
    """Raise AssertionError where ``schema`` leaves Foxglove's JSON Schema subset."""
    assert schema.get("type") == "object", f"{path}: not an object"
    assert isinstance(schema.get("properties"), Mapping), f"{path}: no properties"
    for name, prop in schema["properties"].items():
        where = f"{path}.{name}"
        assert not {"$ref", "anyOf", "oneOf", "allOf"} & set(prop), where
        assert prop.get("type") in _TYPES, f"{where}: type {prop.get('type')!r}"
        if prop["type"] == "object":
            foxglove_decodes(prop, where)
        elif prop["type"] == "array":
            items = prop.get("items")
            assert isinstance(items, Mapping), f"{where}: no items"
            assert items.get("type") in _TYPES - {"array"}, f"{where}[]"
            if items["type"] == "object":
                foxglove_decodes(items, f"{where}[]")
        elif prop["type"] == "string":
            assert prop.get("contentEncoding") in (None, "base64"), where
