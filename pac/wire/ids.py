"""The syntax of the protocol's strings (docs/protocol.md §4.3): ids (key chunks: vehicle, wid,
fid, role, process id), run ids and parameter names (the keys of ``theta``).

Each syntax is a regex checked once per distinct string, then remembered: ids repeat (one run
id, a bank's wids, its replicas' fids), so a receiver's check is a set lookup.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Mapping
from typing import Any, Final

from pac.core import checks
from pac.wire.rejects import RejectReason, _fail

_RUN: Final = r"[!-~]{1,128}"
_PARAM: Final = r"[A-Za-z_][A-Za-z0-9_]{0,31}"


class _Syntax:
    """Strings of one syntax, checked by a regex once and then remembered (ids repeat: one
    run id, a bank's wids, its replicas' fids)."""

    def __init__(self, pattern: str, what: str) -> None:
        self.regex = re.compile(pattern)
        self.what = what
        self.known: set[str] = set()

    def ok(self, values: Collection[str]) -> bool:
        """Whether every one of ``values`` (str) matches."""
        if self.known.issuperset(values):
            return True
        if not all(self.regex.fullmatch(v) for v in values):
            return False
        if len(self.known) > 4096:  # strings an attacker made up: forget them
            self.known.clear()
        self.known.update(values)
        return True

    def check(self, path: str, value: str) -> None:
        if not self.ok((value,)):
            raise _fail(path, self.what, value, RejectReason.RANGE)

    def check_all(self, path: str, values: tuple[str, ...]) -> None:
        if not self.ok(values):
            i = next(i for i, v in enumerate(values) if not self.regex.fullmatch(v))
            raise _fail(f"{path}[{i}]", self.what, values[i], RejectReason.RANGE)

    def check_keys(self, path: str, mapping: Mapping[str, Any]) -> None:
        if not self.ok(mapping.keys()):
            key = next(k for k in mapping if not self.regex.fullmatch(k))
            raise _fail(f"{path} key", self.what, key, RejectReason.RANGE)


_IDS: Final = _Syntax(checks.ID_PATTERN, f"expected id matching {checks.ID_PATTERN}")
_RUNS: Final = _Syntax(_RUN, "expected 1-128 printable non-space ASCII chars")
_PARAMS: Final = _Syntax(_PARAM, f"expected parameter name {_PARAM}")


def _check_id(path: str, value: Any) -> str:
    """An id by the one rule of :data:`pac.core.checks.ID_PATTERN` (a key chunk, a process
    name, a certificate identity's suffix)."""
    if not isinstance(value, str):
        raise _fail(path, "expected str id", value, RejectReason.TYPE)
    _IDS.check(path, value)
    return value
