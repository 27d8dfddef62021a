"""Typed configs: a config is a frozen msgspec struct whose annotations are its rules
(``Annotated[int, Meta(ge=1, le=65535, description=...)]``: bounds, patterns and lengths that
msgspec checks, and the field's meaning), each default and constraint written once.

:func:`convert` reads one from a TOML table or a mapping and turns msgspec's refusal into a
:class:`pac.core.checks.FieldError` that names the field's path, the bad value and the rule,
as every check of :mod:`pac.core.checks` does: ``'hosts.west.ports[0]' = 0: must be an integer
>= 1 and <= 65535``. :class:`Config` is their base: one built in code is checked as one read
from a file, and its :meth:`Config._check` holds the rules between fields. :func:`rule` is the
text of a type's rule (``Meta(extra={"rule": ...})`` says it where the type cannot), and
:func:`fields` lists a struct's fields for the docs' tables.
"""

from __future__ import annotations

import re
import sys
import types
import typing
from collections.abc import Callable
from contextvars import ContextVar
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Annotated, Any, ClassVar, Final, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct
from msgspec.structs import force_setattr

from pac.core import checks

C = TypeVar("C", bound=Struct)

FLOAT_MAX: Final = sys.float_info.max
#: A finite number > 0 (NaN fails both bounds, infinity the upper).
Positive = Annotated[float, Meta(gt=0.0, le=FLOAT_MAX)]
#: A non-empty string.
Text = Annotated[str, Meta(min_length=1)]
#: An id by the one id rule (:data:`pac.core.checks.ID_PATTERN`).
Id = Annotated[str, Meta(pattern=f"^{checks.ID_PATTERN}$", extra={"rule": checks.ID_RULE})]

_CONVERTING: Final[ContextVar[bool]] = ContextVar("pac_config_converting", default=False)


class Config(Struct, frozen=True, forbid_unknown_fields=True):
    """Base of the typed configs. ``__post_init__`` runs on construction, on
    :func:`msgspec.structs.replace` and on :func:`convert`: a config built in code is first
    converted as a file's table is (every field's type and range, tuples for lists), then
    every config gets :meth:`_check`. A config built in code raises its class's ``error``
    (a FieldError unless the class names its own type) naming ``<ClassName>.<field>``."""

    error: ClassVar[Callable[[str], Exception] | None] = None

    def __post_init__(self) -> None:
        if _CONVERTING.get():
            self._check()
            return
        cls = type(self)
        try:
            clean = convert({f.encode_name: getattr(self, f.name)
                             for f in msgspec.structs.fields(cls)}, cls, cls.__name__)
        except checks.FieldError as exc:
            raise exc if cls.error is None else cls.error(str(exc)) from None
        for name in cls.__struct_fields__:
            force_setattr(self, name, getattr(clean, name))

    def _check(self) -> None:
        """The rules between fields (one function each); FieldError names the field."""


def convert(data: Any, cls: type[C], path: str = "") -> C:
    """``data`` (a TOML table, a mapping of keyword arguments) as the struct ``cls``, strictly
    (no bool for an int, no string for a number, no unknown key); FieldError naming the field
    under ``path`` (the table's own path, "" at the top) otherwise."""
    token = _CONVERTING.set(True)
    try:
        return msgspec.convert(data, cls, dec_hook=_paths)
    except msgspec.ValidationError as exc:
        raise _field_error(exc, data, cls, path) from None
    finally:
        _CONVERTING.reset(token)


# ---------------------------------------------------------------------------------------------
# msgspec's errors as field errors

_AT: Final = re.compile(r"^(?P<what>.*) - at `(?P<key>key` in `)?(?P<path>\$[^`]*)`$", re.S)
_SEGMENT: Final = re.compile(r"\.(?P<name>[^.\[]+)|\[(?P<index>\d+|\.\.\.)\]")
_UNKNOWN: Final = re.compile(r"Object contains unknown field `(?P<name>[^`]*)`")
_MISSING: Final = re.compile(r"Object missing required field `(?P<name>[^`]*)`")
_ANY_KEY: Final = object()  # msgspec writes a dict's key as [...]


def _join(path: str, segment: object) -> str:
    if isinstance(segment, int):
        return f"{path}[{segment}]"
    return f"{path}.{segment}" if path else str(segment)


def _field_error(exc: msgspec.ValidationError, data: Any, tp: Any, path: str
                 ) -> checks.FieldError:
    m = _AT.match(str(exc))
    segments: list[object] = []
    for s in _SEGMENT.finditer(m["path"] if m else ""):
        index = s["index"]
        segments.append(s["name"] if index is None else
                        _ANY_KEY if index == "..." else int(index))
    value = data
    for segment in segments:
        tp = _unwrap(tp)
        if segment is _ANY_KEY:  # find the entry msgspec refused, and its own error
            value_tp = typing.get_args(_base(tp))[1]
            for key, entry in value.items():
                try:
                    msgspec.convert(entry, value_tp, dec_hook=_paths)
                except msgspec.ValidationError as inner:
                    return _field_error(inner, entry, value_tp, _join(path, key))
            break  # (not found: report the table)
        tp = _child_type(tp, segment)
        value = value[segment] if not isinstance(value, Struct) else getattr(value, str(segment))
        path = _join(path, segment)
    cause = exc.__cause__
    if isinstance(cause, checks.FieldError):  # a struct's _check, under its table's path
        return _rebased(cause, path)
    if isinstance(cause, ValueError):
        return checks.FieldError(str(cause), path)
    if isinstance(cause, TypeError):  # a hook's refusal (a Path)
        return checks.invalid(path or "(top level)", value, rule(tp))
    if m is not None and m["key"]:  # a dict's key
        key_tp = typing.get_args(_base(tp))[0]
        bad = next(k for k in value if not _converts(k, key_tp))
        title = _meta(key_tp).get("title", "key")
        return checks.FieldError(f"{title} {bad!r} in '{path}': {rule(key_tp)}", path)
    what = str(exc) if m is None else m["what"]  # (no location: the top level itself)
    if (u := _UNKNOWN.match(what)) is not None:
        key = _join(path, u["name"])
        allowed = ", ".join(sorted(f.encode_name for f in _struct_fields(_unwrap(tp))))
        return checks.FieldError(f"unknown key '{key}' (allowed: {allowed})", key)
    if (g := _MISSING.match(what)) is not None:
        key = _join(path, g["name"])
        if rule(_child_type(tp, g["name"])).startswith("must be a table"):
            return checks.FieldError(f"missing table [{key}]", key)
        return checks.FieldError(f"missing field '{key}'", key)
    return checks.invalid(path or "(top level)", value, rule(tp))


def _rebased(error: checks.FieldError, path: str) -> checks.FieldError:
    """``error`` of a field of the table at ``path``, its path (``'p' = ...`` or ``p: ...``)
    now the full one."""
    where = _join(path, error.path) if path else error.path
    text = str(error)
    for old, new in ((f"'{error.path}'", f"'{where}'"), (f"{error.path}:", f"{where}:")):
        if text.startswith(old):
            return checks.FieldError(new + text[len(old):], where)
    return checks.FieldError(text, where)


def _paths(tp: type, value: Any) -> Any:
    """A :class:`~pathlib.Path` field from a path or a non-empty string (msgspec's hook for
    the types it does not know)."""
    if tp is Path and isinstance(value, Path | str) and str(value):
        return Path(value)
    raise TypeError(f"not a {tp.__name__}")


def _converts(value: Any, tp: Any) -> bool:
    try:
        msgspec.convert(value, tp, dec_hook=_paths)
    except msgspec.ValidationError:
        return False
    return True


@cache
def _hints(cls: type[Struct]) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _struct_fields(tp: Any) -> tuple[msgspec.structs.FieldInfo, ...]:
    base = _base(tp)
    return msgspec.structs.fields(base) if isinstance(base, type) and issubclass(
        base, Struct) else ()


def _child_type(tp: Any, segment: object) -> Any:
    """The type of ``tp``'s field or entry ``segment``."""
    base = _base(_unwrap(tp))
    if isinstance(base, type) and issubclass(base, Struct):
        for f in msgspec.structs.fields(base):
            if f.encode_name == segment:
                return _hints(base)[f.name]
        return Any
    args = typing.get_args(base)
    origin = typing.get_origin(base)
    if origin is dict:
        return args[1]
    if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        return args[segment] if isinstance(segment, int) and segment < len(args) else Any
    return args[0] if args else Any


def _unwrap(tp: Any) -> Any:
    """``X`` of ``X | None`` (an optional field's rule is its value's)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        arms = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(arms) == 1:
            return arms[0]
    return tp


def _base(tp: Any) -> Any:
    """``tp`` without its Annotated metadata."""
    while typing.get_origin(tp) is Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def _meta(tp: Any) -> dict[str, Any]:
    """Every constraint and note of ``tp``'s Meta (outer ones win), ``extra`` merged in."""
    out: dict[str, Any] = {}
    while typing.get_origin(tp) is Annotated:
        tp, *metas = typing.get_args(tp)
        for meta in metas:
            if isinstance(meta, Meta):
                for name in ("gt", "ge", "lt", "le", "pattern", "min_length", "max_length",
                             "title", "description"):
                    if getattr(meta, name) is not None:
                        out.setdefault(name, getattr(meta, name))
                for name, v in (meta.extra or {}).items():
                    out.setdefault(name, v)
    return out


def rule(tp: Any) -> str:
    """The rule of a value of type ``tp`` as the errors and the docs write it: ``must be an
    integer >= 0``; ``Meta(extra={"rule": ...})`` where the type cannot say it."""
    tp = _unwrap(tp)
    meta = _meta(tp)
    if "rule" in meta:
        return str(meta["rule"])
    base = _base(tp)
    le = meta.get("le")
    bounds = checks.bounds_text(meta.get("gt"), meta.get("ge"), meta.get("lt"),
                                None if le == FLOAT_MAX else le)
    then = f" {bounds}" if bounds else ""
    if base is bool:
        return "must be true or false"
    if base is int:
        return "must be an integer" + then
    if base is float:
        return "must be a finite number" + then
    if base is Path:
        return "must be a path"
    if base is str:
        return "must be a non-empty string" if meta.get("min_length") == 1 else "must be a string"
    if typing.get_origin(base) is Literal:
        return "must be one of " + ", ".join(repr(o) for o in typing.get_args(base))
    origin = typing.get_origin(base)
    if origin in (list, tuple):
        args = typing.get_args(base)
        return "must be a list" + (f", each {rule(args[0]).removeprefix('must be ')}"
                                   if args else "")
    return "must be a table"


# ---------------------------------------------------------------------------------------------
# the docs' field tables


@dataclass(frozen=True)
class FieldDoc:
    """One field of a struct for a docs table: its key (as a file writes it), default (None
    when required), rule and meaning; ``default_text``: the default in words, where it follows
    from other fields (``Meta(extra={"default": ...})``)."""

    key: str
    default: Any
    required: bool
    rule: str
    meaning: str
    default_text: str = ""


def fields(cls: type[Struct]) -> list[FieldDoc]:
    """``cls``'s fields in order, each with its rule and meaning (``Meta(description=...)``)."""
    out = []
    for f in msgspec.structs.fields(cls):
        hint = _hints(cls)[f.name]
        default = (f.default if f.default is not msgspec.NODEFAULT else
                   f.default_factory() if f.default_factory is not msgspec.NODEFAULT else None)
        meta = _meta(_unwrap(hint))
        out.append(FieldDoc(f.encode_name, default, f.required, rule(hint),
                            str(meta.get("description", "")), str(meta.get("default", ""))))
    return out
