"""Key expressions by zenoh's own rules (``zenoh.KeyExpr``), so that :class:`~pac.bus.MemoryBus`
accepts, refuses and matches exactly what :class:`~pac.bus.ZenohBus` does.

Chunks are separated by ``/`` and non-empty; ``*`` is one chunk, ``**`` any number of chunks
(none included), ``$*`` part of a chunk; only the canonical form is accepted (``**/**`` is
written ``**``, ``**/*`` is written ``*/**``); ``#`` and ``?`` are forbidden. Matching is
``zenoh.KeyExpr.intersects``: some concrete key matches both expressions.
"""

from __future__ import annotations

import re
from typing import Final

import zenoh

from pac.bus.base import KeyExprError

# zenoh's message is "Invalid Key Expr `a//b`: <reason> at <its source file>:<line>."
_ZENOH_PREFIX: Final = re.compile(r"^Invalid Key Expr `.*?`: ")
_ZENOH_SOURCE: Final = re.compile(r"\s+at \S+\.rs:\d+\.?$")


def parse_key_expr(expr: str) -> zenoh.KeyExpr:
    """``expr`` parsed by zenoh; :class:`KeyExprError` naming it and zenoh's reason if invalid."""
    if not isinstance(expr, str):
        raise KeyExprError(f"key expression: expected str, got {expr!r}")
    try:
        return zenoh.KeyExpr(expr)
    except zenoh.ZError as exc:
        reason = _ZENOH_SOURCE.sub("", _ZENOH_PREFIX.sub("", str(exc)))
        raise KeyExprError(f"key expression {expr!r}: {reason}") from None


def validate_key_expr(expr: str) -> str:
    """Return ``expr`` if zenoh accepts it as a key expression, else raise :class:`KeyExprError`."""
    parse_key_expr(expr)
    return expr


def is_concrete(expr: str) -> bool:
    """True if the (valid) ``expr`` has no wildcard (``*``, ``**`` or ``$*``): one key only."""
    return "*" not in validate_key_expr(expr)


def require_concrete(key: str, what: str) -> str:
    """``key`` if it is one concrete key, else :class:`KeyExprError` naming ``what`` and it."""
    if not is_concrete(key):
        raise KeyExprError(f"{what}: expected a concrete key, got {key!r}")
    return key
