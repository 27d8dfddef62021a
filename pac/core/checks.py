"""Field checks for configuration read from files and keyword arguments (scenarios, launch
manifests, chaos runs): each returns the value it checked, converted, or raises
:class:`FieldError` naming the field's path, the bad value and the rule, as in
``'plant.u_max' = -2.0: must be a finite number > 0``. A module turns them into its own error
type with :func:`reported_as`.

One rule for ids (:data:`ID_PATTERN`, :func:`identifier`): hypothesis, fusion replica, vehicle
and host ids. An id is a zenoh key chunk (``pac/<vehicle>/worker/<wid>/report``: no ``/``,
``*``, ``$``, ``#`` or ``?``), part of a process name and of its log file
(``worker-<wid>.log``: no path separator, no leading ``.``), a command-line value
(``--id <wid>``: a leading ``-`` would read as an option) and part of a certificate identity
(``worker-<wid>``, its common name and ``worker-<wid>.pem``: identities have at most 64
characters, an X.509 common name too, and the role prefix takes 7). So: 1 to 32 ASCII letters,
digits, ``_`` and ``-``, starting with a letter or digit — what scenario files and manifests
already accepted, bounded.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Final, TypeVar

T = TypeVar("T")

ID_PATTERN: Final = r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}"
ID_RULE: Final = "must be an id: 1-32 letters, digits, _ or -, starting with a letter or digit"
_ID_RE: Final = re.compile(ID_PATTERN)


class FieldError(ValueError):
    """A field breaks a rule; the message names it (``path``, dotted: ``truth[1].t_start``)."""

    def __init__(self, message: str, path: str) -> None:
        super().__init__(message)
        self.path = path


def invalid(path: str, value: object, rule: str) -> FieldError:
    """The error of every check: ``'path' = value: rule``."""
    return FieldError(f"'{path}' = {value!r}: {rule}", path)


@contextmanager
def reported_as(error: Callable[[str], Exception]) -> Iterator[None]:
    """Re-raise a :class:`FieldError` of the block as ``error(message)`` (a module's own type:
    ``ScenarioError``, ``ManifestError``, ...)."""
    try:
        yield
    except FieldError as exc:
        raise error(str(exc)) from None


def bounds_text(gt: float | None = None, ge: float | None = None, lt: float | None = None,
                le: float | None = None) -> str:
    """The bounds as the errors of :func:`number` and :func:`integer` write them: ``> 0 and
    <= 10000`` ("" for none)."""
    return " and ".join(f"{op} {b:g}" for op, b in ((">", gt), (">=", ge), ("<", lt), ("<=", le))
                        if b is not None)


def _bounds(gt: float | None, ge: float | None, lt: float | None, le: float | None) -> str:
    text = bounds_text(gt, ge, lt, le)
    return " " + text if text else ""


def number(value: Any, path: str, *, gt: float | None = None, ge: float | None = None,
           lt: float | None = None, le: float | None = None) -> float:
    """A finite real number (not a bool) within the bounds given, as a float."""
    ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
    if ok:
        x = float(value)
        ok = ((gt is None or x > gt) and (ge is None or x >= ge)
              and (lt is None or x < lt) and (le is None or x <= le))
    if not ok:
        raise invalid(path, value, "must be a finite number" + _bounds(gt, ge, lt, le))
    return float(value)


def positive(value: Any, path: str) -> float:
    """A finite number > 0."""
    return number(value, path, gt=0.0)


def integer(value: Any, path: str, *, ge: int | None = None, le: int | None = None) -> int:
    """An integer (not a bool) within the bounds given."""
    if (isinstance(value, bool) or not isinstance(value, int)
            or (ge is not None and value < ge) or (le is not None and value > le)):
        raise invalid(path, value, "must be an integer" + _bounds(None, ge, None, le))
    return value


def boolean(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise invalid(path, value, "must be true or false")
    return value


def choice(value: Any, path: str, options: Sequence[T]) -> T:
    """One of ``options``."""
    for option in options:
        if type(value) is type(option) and value == option:
            return option
    raise invalid(path, value, "must be one of " + ", ".join(repr(o) for o in options))


def string(value: Any, path: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value:
        raise invalid(path, value, "must be a non-empty string")
    return value


def matches(value: Any, path: str, pattern: re.Pattern[str], rule: str) -> str:
    """A string matching ``pattern`` whole; ``rule`` says what that means."""
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise invalid(path, value, rule)
    return value


def identifier(value: Any, path: str) -> str:
    """An id (:data:`ID_PATTERN`, see the module docstring)."""
    return matches(value, path, _ID_RE, ID_RULE)


def is_identifier(value: object) -> bool:
    return isinstance(value, str) and _ID_RE.fullmatch(value) is not None


def table(value: Any, path: str, allowed: Collection[str]) -> dict[str, Any]:
    """A table (dict) with no key outside ``allowed``; ``path`` is its own ("" at the top)."""
    if not isinstance(value, dict):
        raise invalid(path or "(top level)", value, "must be a table")
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        key = f"{path}.{unknown[0]}" if path else unknown[0]
        raise FieldError(f"unknown key '{key}' (allowed: {', '.join(sorted(allowed))})", key)
    return value


def required(t: Mapping[str, Any], key: str, path: str) -> Any:
    """``t[key]`` of the table at ``path`` ("" at the top)."""
    full = f"{path}.{key}" if path else key
    if key not in t:
        raise FieldError(f"missing field '{full}'", full)
    return t[key]
