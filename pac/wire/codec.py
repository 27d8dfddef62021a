"""The encoding (docs/protocol.md §4, §5): the protocol version, the limits of §4.2, the
msgspec wire types, one wire struct per message of docs/protocol.md §6, and :class:`_Codec`,
which builds, encodes and strictly decodes the messages of one class through its wire struct.

Decoding has two paths (:meth:`_Codec.decode`): msgspec decodes into the wire struct, checking
every type and range in C, and the result is accepted as it is when the payload is exactly
the bytes ``encode()`` writes; any other payload takes the general path (msgpack unpacking
that refuses bin, ext, duplicate keys, deep nesting, then msgspec's conversion), which also
names the first violation. The rules a type cannot say are the message's own
(:mod:`pac.wire.messages` hands them to its codec as ``check``).
"""

from __future__ import annotations

import math
import re
import sys
import typing
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Annotated, Any, Final, Literal

import msgpack
import msgspec
from msgspec import Meta, Struct

from pac.wire.rejects import RejectReason, WireError, _fail

PROTOCOL_VERSION: Final = 2
"""Version carried in every message's ``v`` field; a receiver rejects any other value."""

MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Largest payload accepted (and produced)."""
MAX_TICK: Final = 10**9
"""Largest tick index accepted (about 3 years at dt = 0.1 s)."""
MAX_EPOCH: Final = 2**53 - 1
"""Largest epoch (docs/protocol.md §4.3): exact in a double, so JSON observers keep it."""
MAX_ENTRIES: Final = 256
"""Largest number of entries in a map or id list (hypotheses per bank)."""
MAX_THETA: Final = 16
"""Largest number of parameters in a hypothesis θ."""
MAX_DEPTH: Final = 8
"""Deepest nesting of maps/arrays accepted anywhere in a payload."""
MAX_VALUES: Final = 16 * MAX_ENTRIES
"""Most values (map and array entries, at every depth) in a payload: more than three times
the largest message (a FusionControl of 256 hypotheses, about 1300). Checked first on the
general path, so a payload of 60 000 empty arrays is refused after 4096 of them, not after
visiting them all (which cost 150 ms per payload and let a spray of them delay a worker's
report past fusion's deadline)."""


# ---------------------------------------------------------------------------------------------
# wire types: the constraints msgspec checks in C while it decodes (docs/protocol.md §4)

_FLOAT_MAX: Final = sys.float_info.max

Finite = Annotated[float, Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]  # NaN fails both bounds
Tick = Annotated[int, Meta(ge=0, le=MAX_TICK)]
Count = Annotated[int, Meta(ge=0, le=2**63 - 1)]
# the syntax of ids is checked after decoding (pac.wire.ids: a set lookup, not a regex per
# string)
Id = Annotated[str, Meta(min_length=1, max_length=64)]
RunId = Annotated[str, Meta(min_length=1, max_length=128)]
ParamName = Annotated[str, Meta(min_length=1, max_length=32)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]
Version = Literal[2]
Epoch = Annotated[int, Meta(ge=1, le=MAX_EPOCH)]
Vec3 = tuple[Finite, Finite, Finite]
WireMat3 = tuple[Vec3, Vec3, Vec3]
Ids = Annotated[tuple[Id, ...], Meta(max_length=MAX_ENTRIES)]
Theta = Annotated[dict[ParamName, Finite], Meta(min_length=1, max_length=MAX_THETA)]
Posterior = Annotated[dict[Id, Probability], Meta(max_length=MAX_ENTRIES)]
Counts = Annotated[dict[Id, Count], Meta(max_length=MAX_ENTRIES)]
Positive = Annotated[float, Meta(gt=0.0, le=_FLOAT_MAX)]
SlotIndex = Annotated[int, Meta(ge=0, le=MAX_ENTRIES - 1)]
Leader = Annotated[int, Meta(ge=-1, le=MAX_ENTRIES - 1)]  # -1: no leader


# ---------------------------------------------------------------------------------------------
# one wire struct per message (docs/protocol.md §6): field order = key order on the wire, types
# and ranges checked by msgspec, optional fields omitted when absent


class _MeasurementWire(Struct, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    t: Finite
    z: Finite
    u_applied: Finite
    psi_cmd: Finite


class _TruthWire(Struct, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    t: Finite
    x: Vec3
    J: Annotated[float, Meta(gt=0.0, le=_FLOAT_MAX)]


class _WorkerReportWire(Struct, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    wid: Id
    theta: Theta
    loglik: Finite
    u: Finite
    x: Vec3
    P: WireMat3


class _FusionControlWire(Struct, omit_defaults=True, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    u: Finite
    posterior: Posterior
    x: Vec3
    alive: Ids
    missing: Ids
    fallback: bool
    rejected: Count
    implausible: Counts = {}
    quarantined: Ids = ()
    readopted: Count = 0


class BankSlot(Struct, frozen=True, gc=False):
    """A running hypothesis of a moving bank: its id and θ = (J, C) (docs/protocol.md §6.9)."""

    id: Id
    J: Positive
    C: Positive


Slots = Annotated[tuple[BankSlot, ...], Meta(min_length=1, max_length=MAX_ENTRIES)]


class BankMove(Struct, frozen=True, gc=False):
    """A move of a moving bank (docs/protocol.md §6.9): decided at tick ``k``, the newcomer
    ``added`` takes slot ``index`` from ``retired`` at k + 1."""

    k: Tick
    kind: Literal["extend", "refine"]
    index: SlotIndex
    added: BankSlot
    retired: BankSlot


class BankSnapshot(Struct, frozen=True, gc=False):
    """A moving bank as a replica holds it (FusionState.bank): its slots in slot order and
    the rule's memory (leader slot, its streak, hypotheses added so far)."""

    slots: Slots
    leader: Leader
    streak: Count
    added: Count


class _FusionStateWire(Struct, omit_defaults=True, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    x: Vec3
    P: WireMat3
    posterior: Posterior
    bank: BankSnapshot | None = None


class _BankWire(Struct, omit_defaults=True, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    slots: Slots
    leader: Leader
    streak: Count
    added: Count
    move: BankMove | None = None


class _HeadingCommandWire(Struct, omit_defaults=True, gc=False):
    v: Version
    psi_cmd: Finite
    run: RunId | None = None
    t: Finite | None = None
    k: Tick | None = None


class _ProbeWire(Struct, omit_defaults=True, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    n: Tick
    unheard: Ids = ()


class _ReadyWire(Struct, omit_defaults=True, gc=False):
    v: Version
    run: RunId
    epoch: Epoch
    n: Tick
    role: Literal["worker", "fusion"]
    id: Id
    heard: Ids
    wid: Id | None = None


# ---------------------------------------------------------------------------------------------
# the codec of one message class

_encode: Final = msgspec.msgpack.Encoder().encode
_convert: Final = msgspec.convert
_asdict: Final = msgspec.structs.asdict
_new: Final = object.__new__
_setattr: Final = object.__setattr__
_ERROR_RE: Final = re.compile(r"(?P<what>.*?)(?: - at `(?P<key>key` in `)?\$(?P<path>[^`]*)`)?",
                              re.S)
_STEP_RE: Final = re.compile(r"\.(\w+)|\[(\d+|\.\.\.)\]")
_SETS: Final = (set, frozenset)


def _plain(value: Any) -> Any:
    """numpy scalars/arrays -> Python objects, also inside lists, tuples and mappings."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else value


class _Codec:
    """Construction, decoding and error reporting of one message class.

    The codec binds itself to ``cls`` (``cls._codec``): the class's constructor validates
    through :meth:`construct`, and ``encode()`` writes the wire struct it keeps.
    """

    def __init__(self, cls: type[Any], wire: type[Struct], *,
                 check: Callable[[Any], None], maps: tuple[str, ...] = (),
                 arrays: tuple[str, ...] = ()) -> None:
        self.cls = cls
        self.name = cls.__name__
        self.wire = wire
        self.decoder: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(wire)
        self.fields: tuple[str, ...] = wire.__struct_fields__
        self.required = tuple(f.name for f in msgspec.structs.fields(wire) if f.required)
        self.hints = typing.get_type_hints(wire, include_extras=True)
        self.check = check
        self.maps = maps  # fields held as read-only mappings
        self.arrays = arrays  # array fields (and P's rows): a set is refused, not ordered
        cls._codec = self

    def construct(self, msg: object, values: dict[str, Any]) -> None:
        """Validate and normalize the fields of a message built in code, then set them."""
        try:
            s = _convert(values, self.wire)
        except msgspec.ValidationError:
            values = {k: _plain(v) for k, v in values.items()}
            try:
                s = _convert(values, self.wire)
            except msgspec.ValidationError as exc:
                raise self._reject(exc, values) from None
        for f in self.arrays:
            a = values[f]
            if isinstance(a, _SETS) or (f == "P" and (  # P: 3 rows, convert checked it
                    isinstance(a[0], _SETS) or isinstance(a[1], _SETS) or isinstance(a[2], _SETS))):
                raise _fail(f"{self.name}.{f}", "expected array, not a set", a,
                            RejectReason.TYPE)
        self.check(s)
        d = _asdict(s)
        for f in self.maps:
            d[f] = MappingProxyType(d[f])
        _setattr(msg, "__dict__", d)
        _setattr(msg, "_wire", s)

    def decode(self, payload: Any) -> Any:
        """The message of ``payload``, or WireError.

        Fast path: msgspec decodes into the wire struct, checking every type and range in C,
        and the payload is accepted as it is only if it is exactly the bytes ``encode()``
        writes: then it has no duplicate key, no unknown field, no missing one. Any other
        payload (a foreign encoder's field order, float32, an int for a float, extra fields,
        or a rejection) takes the strict general path, which also names the first violation.
        """
        if type(payload) is bytes and len(payload) <= MAX_PAYLOAD_BYTES:
            try:
                s = self.decoder.decode(payload)
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                pass
            else:
                if _encode(s) == payload:
                    return self._message(s)
        return self._message(self._general(payload))

    def _general(self, payload: Any) -> Struct:
        m = _unpack(self.name, payload)
        for f in self.required:
            if f not in m:
                raise WireError(f"{self.name}.{f}: required field missing",
                                field=f"{self.name}.{f}", reason=RejectReason.MISSING)
        known = {f: m[f] for f in self.fields if f in m}
        try:
            s: Struct = _convert(known, self.wire)
        except msgspec.ValidationError as exc:
            raise self._reject(exc, known) from None
        return s

    def _message(self, s: Struct) -> Any:
        self.check(s)
        msg = _new(self.cls)
        d = _asdict(s)
        for f in self.maps:
            d[f] = MappingProxyType(d[f])
        _setattr(msg, "__dict__", d)
        _setattr(msg, "_wire", s)
        return msg

    def _reject(self, exc: msgspec.ValidationError, values: Mapping[str, Any]) -> WireError:
        """msgspec's error as a WireError: reason, the field's path and its value."""
        m = _ERROR_RE.fullmatch(str(exc))
        assert m is not None
        what, where = m["what"], self.name
        value: Any = values
        hint: Any = None
        try:
            for attr, index in _STEP_RE.findall(m["path"] or ""):
                if attr:
                    where, value = f"{where}.{attr}", value[attr]
                    hint = self.hints.get(attr, hint)  # a nested struct's field: its parent's
                elif index != "...":
                    where, value = f"{where}[{index}]", value[int(index)]
                else:  # msgspec does not say which entry of a map: find it
                    key, value = self._bad_entry(hint, value)
                    where = f"{where}[{key!r}]"
            if m["key"]:
                where, value = f"{where} key", self._bad_entry(hint, value)[0]
        except (LookupError, TypeError, ValueError):
            pass  # (a set, or an entry not found) report the container
        if isinstance(value, float) and not math.isfinite(value) and ", got `" not in what:
            return _fail(where, "expected finite float", value, RejectReason.NONFINITE)
        if what.startswith("Invalid enum value"):
            if where.endswith(".v"):
                return _fail(where, f"unsupported protocol version (this side speaks "
                             f"{PROTOCOL_VERSION})", value, RejectReason.VERSION)
            what = f"expected one of {typing.get_args(hint)}"
            reason = RejectReason.RANGE
        elif what.startswith("Object missing required field"):  # in a nested map
            reason = RejectReason.MISSING
        elif ", got `" in what:  # "Expected `float`, got `str`"
            what, reason = what[: what.index(", got `")], RejectReason.TYPE
        else:  # a range, a length, a pattern
            reason = RejectReason.RANGE
        return _fail(where, (what[:1].lower() + what[1:]).replace("`", ""), value, reason)

    @staticmethod
    def _bad_entry(hint: Any, mapping: Mapping[Any, Any]) -> tuple[Any, Any]:
        for key, value in mapping.items():
            try:
                _convert({key: value}, hint)
            except msgspec.ValidationError:
                return key, value
        raise LookupError



# ---------------------------------------------------------------------------------------------
# the general path: any msgpack map, refused on the first violation


def _check_version(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(f"{name}.v", "expected int protocol version", v, RejectReason.TYPE)
    if v != PROTOCOL_VERSION:
        raise _fail(f"{name}.v", f"unsupported protocol version (this side speaks "
                    f"{PROTOCOL_VERSION})", v, RejectReason.VERSION)



def _pairs(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if not isinstance(key, str):
            raise _fail("map key", "expected str", key, RejectReason.NOT_MAP)
        if key in out:
            raise _fail("map key", "duplicate key", key, RejectReason.NOT_MAP)
        out[key] = value
    return out


_ALLOWED = (str, int, float, bool, type(None), list, dict)


def _check_plain(name: str, root: dict[str, Any]) -> None:
    """Reject values msgpack can carry but this protocol never uses (bin, ext, timestamps),
    and payloads of more than :data:`MAX_VALUES` values. A value's path is formatted only
    for the error."""
    def path(node: tuple[Any, ...] | None) -> str:
        parts = []
        while node is not None:
            node, key = node
            parts.append(f"[{key!r}]" if node is not None else f".{key}")
        return name + "".join(reversed(parts))

    stack: list[tuple[tuple[Any, ...], Any, int]] = [((None, k), v, 1) for k, v in root.items()]
    seen = len(stack)
    while stack:
        where, value, depth = stack.pop()
        if not isinstance(value, _ALLOWED):
            raise _fail(path(where), f"unsupported msgpack type {type(value).__name__}", value,
                        RejectReason.TYPE)
        if isinstance(value, (list, dict)):
            if depth >= MAX_DEPTH:
                raise _fail(path(where), f"nesting deeper than {MAX_DEPTH}", "...",
                            RejectReason.RANGE)
            seen += len(value)
            if seen > MAX_VALUES:
                raise _fail(name, f"more than {MAX_VALUES} values", "...", RejectReason.SIZE)
            items = value.items() if isinstance(value, dict) else enumerate(value)
            stack.extend(((where, k), v, depth + 1) for k, v in items)


def _unpack(name: str, payload: Any) -> dict[str, Any]:
    """Bytes -> top-level map of plain values with a supported version (the general path)."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _fail(name, "expected bytes payload", type(payload).__name__, RejectReason.SIZE)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise _fail(name, f"payload larger than {MAX_PAYLOAD_BYTES} bytes",
                    f"{len(payload)} bytes", RejectReason.SIZE)
    try:
        obj = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_pairs,
            max_str_len=MAX_PAYLOAD_BYTES, max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=4 * MAX_ENTRIES, max_map_len=4 * MAX_ENTRIES,
            max_ext_len=MAX_PAYLOAD_BYTES,
        )
    except WireError:
        raise
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise _fail(name, f"invalid msgpack ({exc})", bytes(payload[:24]),
                    RejectReason.MSGPACK) from None
    if not isinstance(obj, dict):
        # not repr(obj): the unpacker allows arrays nested 1024 deep, past repr's recursion
        # limit (RecursionError, not WireError, would reach the service)
        raise _fail(name, "expected a msgpack map at top level", type(obj).__name__,
                    RejectReason.NOT_MAP)
    _check_plain(name, obj)
    if "v" not in obj:
        raise WireError(f"{name}.v: required field missing", field=f"{name}.v",
                        reason=RejectReason.MISSING)
    _check_version(name, obj["v"])
    return obj

