"""The encoding (docs/protocol.md §4, §5): the protocol version, the limits of §4.2, the
msgspec field types, and :class:`WireMessage`, the base of every message struct, which
validates a message built in code, encodes it and strictly decodes one.

A message is a frozen msgspec struct (:mod:`pac.wire.messages`): its annotations are the
types and ranges msgspec checks in C while it decodes, its ``_check`` the rules a type cannot
say, which ``__post_init__`` runs on every decoded message. A message built in code is
checked as a receiver checks it: ``__post_init__`` encodes it, decodes those bytes strictly
and keeps the decoded fields (plain Python values: numpy scalars and arrays become floats,
ints and tuples), so a sender can never publish garbage.

Decoding has two paths (:func:`decode_message`): msgspec decodes into the struct, checking
every type and range in C, and the result is accepted as it is when the payload is exactly
the bytes ``encode()`` writes; any other payload takes the general path (msgpack unpacking
that refuses bin, ext, duplicate keys, deep nesting, then msgspec's conversion), which also
names the first violation (:func:`_violation`: msgspec judges each level of the value).
"""

from __future__ import annotations

import math
import sys
import types
import typing
from collections.abc import Mapping
from contextvars import ContextVar
from functools import cache
from typing import Annotated, Any, Final, Literal, TypeVar

import msgpack
import msgspec
from msgspec import Meta, Struct
from msgspec.structs import astuple, force_setattr

from pac.wire.rejects import RejectReason, WireError, _fail

PROTOCOL_VERSION: Final = 5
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
MAX_STATES: Final = 16
"""Largest state size n of a model: the length of a state vector, the rows (and columns) of a
covariance."""
MAX_OUTPUTS: Final = 16
"""Largest number p of a model's measured outputs: the length of a Measurement's ``z``."""
MAX_DEPTH: Final = 8
"""Deepest nesting of maps/arrays accepted anywhere in a payload."""
MAX_VALUES: Final = 16 * MAX_ENTRIES
"""Most values (map and array entries, at every depth) in a payload: more than three times
a FusionControl of 256 hypotheses (about 1300), twice a WorkerReports of 64 reports of the
paper's model (1795; a larger model's batch holds fewer: ``batch_capacity``). Checked first on the
general path, so a payload of 60 000 empty arrays is refused after 4096 of them, not after
visiting them all: a visit of all of them costs 150 ms per payload, and a spray of such
payloads would delay a worker's report past fusion's deadline (docs/protocol.md §4.2)."""


# ---------------------------------------------------------------------------------------------
# field types: the constraints msgspec checks in C while it decodes (docs/protocol.md §4)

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
Epoch = Annotated[int, Meta(ge=1, le=MAX_EPOCH)]
# a state vector of the run's model (n entries) and an n × n covariance as n rows; that n is
# the model's is the receiver's check (pac.wire.bounds), that P is square the message's
StateVector = Annotated[tuple[Finite, ...], Meta(min_length=1, max_length=MAX_STATES)]
Covariance = Annotated[tuple[StateVector, ...], Meta(min_length=1, max_length=MAX_STATES)]
# a measurement of the run's model's p outputs; that p is the model's is the receiver's check
OutputVector = Annotated[tuple[Finite, ...], Meta(min_length=1, max_length=MAX_OUTPUTS)]
Ids = Annotated[tuple[Id, ...], Meta(max_length=MAX_ENTRIES)]
Theta = Annotated[dict[ParamName, Finite], Meta(min_length=1, max_length=MAX_THETA)]
Posterior = Annotated[dict[Id, Probability], Meta(max_length=MAX_ENTRIES)]
Counts = Annotated[dict[Id, Count], Meta(max_length=MAX_ENTRIES)]
Positive = Annotated[float, Meta(gt=0.0, le=_FLOAT_MAX)]
# a moving bank's θ: its steps are geometric, so every parameter is > 0
PositiveTheta = Annotated[dict[ParamName, Positive], Meta(min_length=1, max_length=MAX_THETA)]
SlotIndex = Annotated[int, Meta(ge=0, le=MAX_ENTRIES - 1)]
Leader = Annotated[int, Meta(ge=-1, le=MAX_ENTRIES - 1)]  # -1: no leader


# ---------------------------------------------------------------------------------------------
# the base of the messages

_encode: Final = msgspec.msgpack.Encoder().encode
_convert: Final = msgspec.convert
_SETS: Final = (set, frozenset)
_DECODING: Final[ContextVar[bool]] = ContextVar("pac_wire_decoding", default=False)
"""True while msgspec builds a message from a payload (types and ranges already checked)."""


class WireMessage(Struct, frozen=True, gc=False, tag_field="v", tag=PROTOCOL_VERSION):
    """Base of the messages: a frozen msgspec struct whose encoding starts with
    ``"v": PROTOCOL_VERSION`` (msgspec's tag), its fields following in declaration order.

    ``__post_init__`` runs on construction, :func:`msgspec.structs.replace` and decoding: a
    decoded message gets its :meth:`_check`; one built in code is first checked as a
    receiver checks it (:func:`_validate_built`).
    """

    @property
    def v(self) -> int:
        """The protocol version every message carries (:data:`PROTOCOL_VERSION`)."""
        return PROTOCOL_VERSION

    def __post_init__(self) -> None:
        if _DECODING.get():
            self._check()
        else:
            _validate_built(self)

    def __hash__(self) -> int:
        """The hash of the fields but the maps (dicts are not hashable; equal messages have
        equal fields, so equal hashes)."""
        return hash(tuple(v for v in astuple(self) if type(v) is not dict))

    def _check(self) -> None:
        """The rules a type cannot say (docs/protocol.md §8); WireError names the field."""

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        out = _encode(self)
        if len(out) > MAX_PAYLOAD_BYTES:
            raise WireError(f"encoded message is {len(out)} bytes > {MAX_PAYLOAD_BYTES}",
                            reason=RejectReason.SIZE)
        return out


W = TypeVar("W", bound=WireMessage)


@cache
def _decoder(cls: type[W]) -> msgspec.msgpack.Decoder[W]:
    return msgspec.msgpack.Decoder(cls)


@cache
def _required(cls: type[WireMessage]) -> tuple[str, ...]:
    """The fields a payload must carry: all that the encoder always writes (every field
    unless the struct omits defaults, then those without one)."""
    omits = cls.__struct_config__.omit_defaults
    return tuple(f.name for f in msgspec.structs.fields(cls) if f.required or not omits)


@cache
def _hints(cls: type[Struct]) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


@cache
def _nested(cls: type[WireMessage]) -> tuple[str, ...]:
    """The fields of ``cls`` that are arrays of messages (WorkerReports.reports)."""
    out = []
    for f, hint in _hints(cls).items():
        base = typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint
        if typing.get_origin(base) is tuple:
            entry = typing.get_args(base)[0]
            if isinstance(entry, type) and issubclass(entry, WireMessage):
                out.append(f)
    return tuple(out)


def _plain_hook(value: Any) -> Any:
    """numpy scalars/arrays -> Python objects, other mappings -> dicts (encoding a message
    built in code); anything else is not a protocol value."""
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(value, Mapping):
        return dict(value)
    raise TypeError(f"not a protocol value: {type(value).__name__}")


_encode_plain: Final = msgspec.msgpack.Encoder(enc_hook=_plain_hook).encode


@cache
def _arrays(cls: type[WireMessage]) -> tuple[tuple[str, bool], ...]:
    """The array fields of ``cls`` and whether each is a matrix (an array of arrays)."""
    def array(hint: Any) -> Any:
        base = typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint
        return base if typing.get_origin(base) is tuple else None

    out = []
    for f, hint in _hints(cls).items():
        base = array(hint)
        if base is not None:
            out.append((f, array(typing.get_args(base)[0]) is not None))
    return tuple(out)


def _encode_built(msg: WireMessage) -> bytes:
    """The bytes of a message built in code, or the WireError of the field that has none. A
    set where the protocol has an array is refused: unordered, its bytes would vary."""
    name = type(msg).__name__
    for f, matrix in _arrays(type(msg)):
        value = getattr(msg, f)
        if isinstance(value, _SETS) or (matrix and isinstance(value, (tuple, list))
                                        and any(isinstance(row, _SETS) for row in value)):
            raise _fail(f"{name}.{f}", "expected array, not a set", value, RejectReason.TYPE)
    try:
        return _encode(msg)
    except (TypeError, OverflowError):
        pass
    try:
        return _encode_plain(msg)
    except (TypeError, OverflowError):
        for f in msg.__struct_fields__:
            value = getattr(msg, f)
            try:
                _encode_plain(value)
            except TypeError:
                raise _fail(f"{name}.{f}", "expected a protocol value", value,
                            RejectReason.TYPE) from None
            except OverflowError:
                raise _fail(f"{name}.{f}", "expected a value within msgpack's range", value,
                            RejectReason.RANGE) from None
        raise


def _validate_built(msg: WireMessage) -> None:
    """Check a message built in code as a receiver checks its bytes, and keep the decoded
    (plain, normalized) fields."""
    cls = type(msg)
    payload = _encode_built(msg)
    token = _DECODING.set(True)
    try:
        clean = _decoder(cls).decode(payload)
    except msgspec.ValidationError as exc:
        if isinstance(exc.__cause__, WireError):
            raise exc.__cause__ from None
        _general(cls, payload)  # names the field
        raise  # (the general path accepted what the decoder refused)
    finally:
        _DECODING.reset(token)
    for f in cls.__struct_fields__:
        force_setattr(msg, f, getattr(clean, f))


# ---------------------------------------------------------------------------------------------
# decoding


def decode_message(cls: type[W], payload: Any) -> W:
    """The message ``cls`` of ``payload``, or WireError.

    Fast path: msgspec decodes into the struct, checking every type and range in C, and the
    payload is accepted as it is only if it is exactly the bytes ``encode()`` writes: then it
    has no duplicate key, no unknown field, no missing one. Any other payload (a foreign
    encoder's field order, float32, an int for a float, extra fields, or a rejection) takes
    the strict general path, which also names the first violation.
    """
    if type(payload) is bytes and len(payload) <= MAX_PAYLOAD_BYTES:
        token = _DECODING.set(True)
        try:
            msg = _decoder(cls).decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            pass
        else:
            if _encode(msg) == payload:
                return msg
        finally:
            _DECODING.reset(token)
    return _general(cls, payload)


def _general(cls: type[W], payload: Any) -> W:
    name = cls.__name__
    m = _unpack(name, payload)
    for f in _required(cls):
        if f not in m:
            raise WireError(f"{name}.{f}: required field missing", field=f"{name}.{f}",
                            reason=RejectReason.MISSING)
    known = {f: m[f] for f in m if f in cls.__struct_fields__}
    for f in _nested(cls):
        # msgspec takes a nested message without its tag: each entry must carry its ``v``
        entries = known.get(f)
        for i, entry in enumerate(entries if type(entries) is list else ()):
            if type(entry) is dict:
                where = f"{name}.{f}[{i}]"
                if "v" not in entry:
                    raise WireError(f"{where}.v: required field missing", field=f"{where}.v",
                                    reason=RejectReason.MISSING)
                _check_version(where, entry["v"])
    token = _DECODING.set(True)
    try:
        return _convert(known | {"v": m["v"]}, cls)
    except msgspec.ValidationError as exc:
        if isinstance(exc.__cause__, WireError):
            raise exc.__cause__ from None
        judges = _field_judges(cls)
        for f, value in known.items():
            try:
                judges[f].decode(_encode(value))
            except msgspec.ValidationError:
                error = _violation(f"{name}.{f}", value, _hints(cls)[f])
                if error is not None:
                    raise error from None
        raise _fail(name, str(exc), known, RejectReason.RANGE) from None
    finally:
        _DECODING.reset(token)


class _Judge(typing.NamedTuple):
    """A field type as :func:`_violation` descends it: a decoder of it (msgspec analyses a
    type once per decoder; ``convert`` would on every call, 70 times slower) and its type
    without ``Annotated``, that type's origin and arguments."""

    hint: Any
    decoder: msgspec.msgpack.Decoder[Any]
    base: Any
    origin: Any
    args: tuple[Any, ...]


_JUDGES: Final[dict[int, _Judge]] = {}


def _judge(hint: Any) -> _Judge:
    """The :class:`_Judge` of ``hint``, kept by the hint's identity (the hints are those of
    the message classes, never freed): hashing a typing alias costs more than decoding."""
    judge = _JUDGES.get(id(hint))
    if judge is None:
        base = typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint
        judge = _JUDGES[id(hint)] = _Judge(hint, msgspec.msgpack.Decoder(hint), base,
                                           typing.get_origin(base), typing.get_args(base))
    return judge


@cache
def _field_judges(cls: type[WireMessage]) -> dict[str, msgspec.msgpack.Decoder[Any]]:
    """A decoder of each field's type, to find the field at fault."""
    return {f: _judge(hint).decoder for f, hint in _hints(cls).items()}


def _what(exc: msgspec.ValidationError) -> str:
    """msgspec's message of a value converted at top level, as a rejection's text: the
    expectation without the type found (``Expected `float`, got `str``` -> ``expected
    float``)."""
    what = str(exc).split(", got `")[0].replace("`", "")
    return what[:1].lower() + what[1:]


def _violation(where: str, value: Any, hint: Any) -> WireError | None:
    """The first violation of ``hint`` by the plain ``value`` (None if it conforms): msgspec
    judges the value, then each entry of an array or map and each field of a nested struct,
    down to the entry at fault; a container whose entries all conform is at fault itself
    (its length)."""
    judge = _judge(hint)
    try:
        judge.decoder.decode(_encode(value))
        return None
    except msgspec.ValidationError as exc:
        error = exc
    base, origin, args = judge.base, judge.origin, judge.args
    if origin in (typing.Union, types.UnionType) and value is not None:
        # X | None, or a number | an array (Measurement.z): the member of the value's kind
        members = [a for a in args if a is not type(None)]
        inner = next((a for a in members if _judge(a).origin is tuple) if type(value) is list
                     else iter(()), members[0])
        return _violation(where, value, inner)
    if origin is tuple and type(value) is list:
        items = [args[0]] * len(value) if args[-1] is Ellipsis else list(args)
        if len(items) == len(value):
            for i, (entry, entry_hint) in enumerate(zip(value, items, strict=True)):
                found = _violation(f"{where}[{i}]", entry, entry_hint)
                if found is not None:
                    return found
        return _fail(where, _what(error), value, RejectReason.RANGE)
    if origin is dict and type(value) is dict:
        key_hint, value_hint = args
        for key, entry in value.items():
            bad_key = _violation(f"{where} key", key, key_hint)
            if bad_key is not None:
                return bad_key
            found = _violation(f"{where}[{key!r}]", entry, value_hint)
            if found is not None:
                return found
        return _fail(where, _what(error), value, RejectReason.RANGE)
    if isinstance(base, type) and issubclass(base, Struct) and type(value) is dict:
        for f in msgspec.structs.fields(base):
            if f.required and f.name not in value:
                return WireError(f"{where}.{f.name}: required field missing",
                                 field=f"{where}.{f.name}", reason=RejectReason.MISSING)
        for f, entry in value.items():
            found = _violation(f"{where}.{f}", entry, _hints(base)[f]) \
                if f in base.__struct_fields__ else None
            if found is not None:
                return found
        return _fail(where, _what(error), value, RejectReason.RANGE)
    what, reason = _leaf(value, base, error)
    return _fail(where, what, value, reason)


_KINDS: Final[dict[Any, tuple[type, ...]]] = {float: (float, int), int: (int,), str: (str,),
                                              bool: (bool,)}


def _leaf(value: Any, base: Any, error: msgspec.ValidationError) -> tuple[str, RejectReason]:
    """The text and reason of a value that does not conform to a scalar type (or is not the
    container its type is): the wrong type, a non-finite float, or out of range."""
    if typing.get_origin(base) is Literal:
        allowed = typing.get_args(base)
        if any(type(value) is type(a) for a in allowed):
            return f"expected one of {allowed}", RejectReason.RANGE
        return _what(error), RejectReason.TYPE
    if type(value) not in _KINDS.get(base, ()):
        return _what(error), RejectReason.TYPE
    if isinstance(value, float) and not math.isfinite(value):
        return "expected finite float", RejectReason.NONFINITE
    return _what(error), RejectReason.RANGE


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

