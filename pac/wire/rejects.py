"""Rejections (docs/protocol.md §8): why a payload or key is refused (:class:`RejectReason`),
the error that says so (:class:`WireError`: the field's path, its truncated value, the reason)
and the count a service keeps of them (:class:`RejectCounter`).

The bottom of the protocol layer: every other module of ``pac.wire`` raises these.
"""

from __future__ import annotations

import threading
from enum import Enum
from typing import Any, Final

_REPR_MAX: Final = 60


class RejectReason(str, Enum):
    """Why a payload (or key) was rejected; the keys of :class:`RejectCounter`."""

    SIZE = "size"  # payload larger than MAX_PAYLOAD_BYTES or not bytes
    MSGPACK = "msgpack"  # not decodable msgpack (bad bytes, trailing data, too deep)
    NOT_MAP = "not_map"  # top level is not a map with string keys (or has duplicate keys)
    MISSING = "missing"  # a required field is absent
    TYPE = "type"  # a field has the wrong type (incl. bool where an int/float is required)
    NONFINITE = "nonfinite"  # NaN or ±inf
    RANGE = "range"  # out of range, wrong length, bad id syntax, asymmetric P, ...
    VERSION = "version"  # v != PROTOCOL_VERSION
    RUN = "run"  # run id differs from the expected one
    EPOCH = "epoch"  # another plant start's message (docs/protocol.md §4.3)
    MISMATCH = "mismatch"  # wid/fid/k in the payload differs from the key or the expected tick
    KEY = "key"  # a key expression that does not parse
    IMPLAUSIBLE = "implausible"  # a worker report the offline bank contradicts (fusion)
    TICK = "tick"  # an unconfirmed jump ahead of the loop's tick, or a report past the next
    ADMISSION = "admission"  # a control from a replica that is not one of the run's
    RATE = "rate"  # over a rate limit (heading commands, state queries)
    OUTPUT = "output"  # the service's own output would be invalid: dropped, not sent


class WireError(ValueError):
    """A message or key violates the protocol.

    Parameters
    ----------
    message
        Human-readable description; names the field and the (truncated) value.
    field
        Dotted path of the offending field (``"WorkerReport.P[1][2]"``), or None.
    reason
        Category used for counting rejections.
    """

    def __init__(
        self, message: str, *, field: str | None = None, reason: RejectReason = RejectReason.TYPE
    ) -> None:
        super().__init__(message)
        self.field = field
        self.reason = reason


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _REPR_MAX else text[: _REPR_MAX - 3] + "..."


def _fail(path: str, what: str, value: Any, reason: RejectReason) -> WireError:
    """The error of field ``path``: ``"<path>: <what>, got <value>"``, the value's repr cut to
    60 characters (docs/protocol.md §8)."""
    return WireError(f"{path}: {what}, got {_short(value)}", field=path, reason=reason)


class RejectCounter:
    """Thread-safe count of rejected payloads by :class:`RejectReason`.

    Services keep one per input and report it (e.g. ``FusionControl.rejected``); one of a
    kind of input (``also``: the service's counter of every input) counts its rejections
    there too.
    """

    def __init__(self, also: RejectCounter | None = None) -> None:
        self._lock = threading.Lock()
        self._counts: dict[RejectReason, int] = {}
        self._last: str | None = None
        self._also = also

    def record(self, error: WireError) -> None:
        """Count one rejection."""
        with self._lock:
            self._counts[error.reason] = self._counts.get(error.reason, 0) + 1
            self._last = str(error)
        if self._also is not None:
            self._also.record(error)

    def count(self, reason: RejectReason | None = None) -> int:
        """Rejections for ``reason``, or in total when None."""
        with self._lock:
            if reason is None:
                return sum(self._counts.values())
            return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """All rejections so far."""
        return self.count()

    @property
    def last(self) -> str | None:
        """Message of the latest rejection, or None."""
        with self._lock:
            return self._last

    def snapshot(self) -> dict[str, int]:
        """``{reason value: count}`` of the non-zero counts."""
        with self._lock:
            return {r.value: c for r, c in self._counts.items()}

    def __repr__(self) -> str:
        return f"RejectCounter({self.snapshot()})"
