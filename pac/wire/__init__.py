"""Wire protocol of the distributed deployment (docs/architecture.md §7, specified in
``docs/protocol.md``).

Key expressions live under ``pac/<vehicle>``; payloads are msgpack maps with string keys whose
``v`` field is :data:`PROTOCOL_VERSION`. One frozen dataclass per message; constructing one
validates every field (so a sender can never publish garbage) and ``encode()`` returns bytes.
Each ``decode_<message>(payload, *, run=None, ...)`` validates strictly and raises
:class:`WireError` naming the bad field and (truncated) value. Types and ranges are checked
by msgspec (in C) against one wire struct per message; the rules a type cannot say (P
symmetric, a posterior summing to 1, distinct ids, no duplicate keys, ...) after it.
:func:`try_decode` is the never-raising form that services use on untrusted input, counting
rejections in a :class:`RejectCounter`.

Timing convention (docs/architecture.md §4): at tick k the plant measures z(k) and reports
``u_applied = u(k-1)``, the control it applied over [k-1, k); control u(k) is applied over
[k, k+1).

This module is pure: no zenoh, no I/O.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import sys
import threading
import typing
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Final, Literal, TypeVar

import msgpack
import msgspec
from msgspec import Meta, Struct

if TYPE_CHECKING:
    from pac.core.scenario import Scenario

log = logging.getLogger(__name__)

PROTOCOL_VERSION: Final = 1
"""Version carried in every message's ``v`` field; a receiver rejects any other value."""

ROOT: Final = "pac"
DEFAULT_VEHICLE: Final = "auv0"

MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Largest payload accepted (and produced)."""
MAX_TICK: Final = 10**9
"""Largest tick index accepted (about 3 years at dt = 0.1 s)."""
MAX_ENTRIES: Final = 256
"""Largest number of entries in a map or id list (hypotheses per bank)."""
MAX_THETA: Final = 16
"""Largest number of parameters in a hypothesis θ."""
PROGRESS_PERIOD_S: Final = 0.01
"""The plant's progress key carries one measurement per this much wall time (every tick of a
real-time loop at up to 100 Hz)."""
MAX_DEPTH: Final = 8
"""Deepest nesting of maps/arrays accepted anywhere in a payload."""

PROBABILITY_SUM_TOL: Final = 1e-6
"""A non-empty posterior must sum to 1 within this tolerance."""
SYMMETRY_RTOL: Final = 1e-6
"""P must satisfy |P_ij - P_ji| <= 1e-12 + SYMMETRY_RTOL * max|P|."""

ROLE_PLANT: Final = "plant"
ROLE_WORKER: Final = "worker"
ROLE_FUSION: Final = "fusion"
ROLE_MONITOR: Final = "monitor"
ROLE_RECORDER: Final = "recorder"

_ID: Final = r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}"
_RUN: Final = r"[!-~]{1,128}"
_PARAM: Final = r"[A-Za-z_][A-Za-z0-9_]{0,31}"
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
    return WireError(f"{path}: {what}, got {_short(value)}", field=path, reason=reason)


# ---------------------------------------------------------------------------------------------
# key expressions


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


_IDS: Final = _Syntax(_ID, f"expected id matching {_ID}")
_RUNS: Final = _Syntax(_RUN, "expected 1-128 printable non-space ASCII chars")
_PARAMS: Final = _Syntax(_PARAM, f"expected parameter name {_PARAM}")


def _check_id(path: str, value: Any) -> str:
    """An id usable as one key chunk: 1-64 chars of [A-Za-z0-9_.-], not starting with . or -."""
    if not isinstance(value, str):
        raise _fail(path, "expected str id", value, RejectReason.TYPE)
    _IDS.check(path, value)
    return value


def vehicle_prefix(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>``: the prefix of every key of one vehicle."""
    return f"{ROOT}/{_check_id('vehicle', vehicle)}"


def vehicle_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/**``: every key of one vehicle (monitor, recorder)."""
    return f"{vehicle_prefix(vehicle)}/**"


def measurement_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/measurement`` (plant -> all, :class:`Measurement`)."""
    return f"{vehicle_prefix(vehicle)}/plant/measurement"


def truth_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/truth`` (telemetry, :class:`Truth`)."""
    return f"{vehicle_prefix(vehicle)}/plant/truth"


def progress_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/progress`` (plant -> ``pac run``: a copy of the measurement, at
    most every :data:`PROGRESS_PERIOD_S` of wall time)."""
    return f"{vehicle_prefix(vehicle)}/plant/progress"


def heading_cmd_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/cmd/heading`` (operator -> plant, :class:`HeadingCommand`)."""
    return f"{vehicle_prefix(vehicle)}/cmd/heading"


def probe_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/probe`` (plant -> all before tick 0, :class:`Probe`)."""
    return f"{vehicle_prefix(vehicle)}/plant/probe"


def ready_key(vehicle: str, role: str, id: str) -> str:
    """``pac/<vehicle>/ready/<role>/<id>`` (a worker's or replica's answer, :class:`Ready`)."""
    return f"{vehicle_prefix(vehicle)}/ready/{_check_id('role', role)}/{_check_id('id', id)}"


def ready_expr(vehicle: str = DEFAULT_VEHICLE, role: str | None = None) -> str:
    """``pac/<vehicle>/ready/**``, or ``pac/<vehicle>/ready/<role>/*`` for one role."""
    if role is None:
        return f"{vehicle_prefix(vehicle)}/ready/**"
    return f"{vehicle_prefix(vehicle)}/ready/{_check_id('role', role)}/*"


def worker_report_key(vehicle: str, wid: str) -> str:
    """``pac/<vehicle>/worker/<wid>/report`` (worker -> fusion, :class:`WorkerReport`)."""
    return f"{vehicle_prefix(vehicle)}/worker/{_check_id('wid', wid)}/report"


def worker_reports_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/worker/*/report``: every worker's report."""
    return f"{vehicle_prefix(vehicle)}/worker/*/report"


def fusion_control_key(vehicle: str, fid: str) -> str:
    """``pac/<vehicle>/fusion/<fid>/control`` (fusion -> plant, :class:`FusionControl`)."""
    return f"{vehicle_prefix(vehicle)}/fusion/{_check_id('fid', fid)}/control"


def fusion_controls_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/fusion/*/control``: every fusion replica's control."""
    return f"{vehicle_prefix(vehicle)}/fusion/*/control"


def fusion_state_key(vehicle: str, fid: str) -> str:
    """``pac/<vehicle>/fusion/<fid>/state`` (queryable, replies :class:`FusionState`)."""
    return f"{vehicle_prefix(vehicle)}/fusion/{_check_id('fid', fid)}/state"


def fusion_states_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/fusion/*/state``: query every fusion replica's state."""
    return f"{vehicle_prefix(vehicle)}/fusion/*/state"


def alive_key(vehicle: str, role: str, id: str) -> str:
    """``pac/<vehicle>/alive/<role>/<id>``: the liveliness token of one process."""
    return f"{vehicle_prefix(vehicle)}/alive/{_check_id('role', role)}/{_check_id('id', id)}"


def alive_expr(vehicle: str = DEFAULT_VEHICLE, role: str | None = None) -> str:
    """``pac/<vehicle>/alive/**``, or ``pac/<vehicle>/alive/<role>/*`` for one role."""
    if role is None:
        return f"{vehicle_prefix(vehicle)}/alive/**"
    return f"{vehicle_prefix(vehicle)}/alive/{_check_id('role', role)}/*"


class KeyKind(str, Enum):
    """What a concrete key addresses."""

    MEASUREMENT = "measurement"
    PROGRESS = "progress"
    TRUTH = "truth"
    HEADING_CMD = "heading_cmd"
    WORKER_REPORT = "worker_report"
    FUSION_CONTROL = "fusion_control"
    FUSION_STATE = "fusion_state"
    ALIVE = "alive"
    PROBE = "probe"
    READY = "ready"


@dataclass(frozen=True)
class ParsedKey:
    """A concrete protocol key taken apart.

    ``id`` is the wid (worker report), fid (fusion control/state) or process id (alive);
    ``role`` is set for alive keys only.
    """

    vehicle: str
    kind: KeyKind
    id: str | None = None
    role: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Parse a concrete key of this protocol.

    Raises
    ------
    WireError
        (reason ``key``) if ``key`` is not one of the protocol's keys.
    """
    if not isinstance(key, str):
        raise _fail("key", "expected str", key, RejectReason.KEY)
    parts = key.split("/")
    try:
        if len(parts) < 3 or parts[0] != ROOT:
            raise ValueError
        vehicle = _check_id("vehicle", parts[1])
        rest = parts[2:]
        if rest == ["plant", "measurement"]:
            return ParsedKey(vehicle, KeyKind.MEASUREMENT)
        if rest == ["plant", "progress"]:
            return ParsedKey(vehicle, KeyKind.PROGRESS)
        if rest == ["plant", "truth"]:
            return ParsedKey(vehicle, KeyKind.TRUTH)
        if rest == ["plant", "probe"]:
            return ParsedKey(vehicle, KeyKind.PROBE)
        if rest == ["cmd", "heading"]:
            return ParsedKey(vehicle, KeyKind.HEADING_CMD)
        if len(rest) == 3 and rest[0] == "worker" and rest[2] == "report":
            return ParsedKey(vehicle, KeyKind.WORKER_REPORT, id=_check_id("wid", rest[1]))
        if len(rest) == 3 and rest[0] == "fusion" and rest[2] in ("control", "state"):
            kind = KeyKind.FUSION_CONTROL if rest[2] == "control" else KeyKind.FUSION_STATE
            return ParsedKey(vehicle, kind, id=_check_id("fid", rest[1]))
        if len(rest) == 3 and rest[0] in ("alive", "ready"):
            kind = KeyKind.ALIVE if rest[0] == "alive" else KeyKind.READY
            return ParsedKey(vehicle, kind, id=_check_id("id", rest[2]),
                             role=_check_id("role", rest[1]))
    except (ValueError, WireError):
        pass
    raise _fail("key", "not a pac protocol key", key, RejectReason.KEY)


def _parse_as(key: str, kind: KeyKind) -> ParsedKey:
    parsed = parse_key(key)
    if parsed.kind is not kind:
        raise _fail("key", f"expected a {kind.value} key", key, RejectReason.KEY)
    return parsed


def wid_from_report_key(key: str) -> str:
    """The wid in ``pac/<vehicle>/worker/<wid>/report``; WireError otherwise."""
    wid = _parse_as(key, KeyKind.WORKER_REPORT).id
    assert wid is not None
    return wid


def fid_from_control_key(key: str) -> str:
    """The fid in ``pac/<vehicle>/fusion/<fid>/control``; WireError otherwise."""
    fid = _parse_as(key, KeyKind.FUSION_CONTROL).id
    assert fid is not None
    return fid


def fid_from_state_key(key: str) -> str:
    """The fid in ``pac/<vehicle>/fusion/<fid>/state``; WireError otherwise."""
    fid = _parse_as(key, KeyKind.FUSION_STATE).id
    assert fid is not None
    return fid


def parse_alive_key(key: str) -> tuple[str, str]:
    """``(role, id)`` of ``pac/<vehicle>/alive/<role>/<id>``; WireError otherwise."""
    parsed = _parse_as(key, KeyKind.ALIVE)
    assert parsed.role is not None and parsed.id is not None
    return parsed.role, parsed.id


# ---------------------------------------------------------------------------------------------
# wire types: the constraints msgspec checks in C while it decodes (docs/protocol.md §4)

_FLOAT_MAX: Final = sys.float_info.max

Finite = Annotated[float, Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]  # NaN fails both bounds
Tick = Annotated[int, Meta(ge=0, le=MAX_TICK)]
Count = Annotated[int, Meta(ge=0, le=2**63 - 1)]
# the syntax of ids is checked after decoding (_Syntax: a set lookup, not a regex per string)
Id = Annotated[str, Meta(min_length=1, max_length=64)]
RunId = Annotated[str, Meta(min_length=1, max_length=128)]
ParamName = Annotated[str, Meta(min_length=1, max_length=32)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]
Version = Literal[1]
Vec3 = tuple[Finite, Finite, Finite]
Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
WireMat3 = tuple[Vec3, Vec3, Vec3]
Ids = Annotated[tuple[Id, ...], Meta(max_length=MAX_ENTRIES)]
Theta = Annotated[dict[ParamName, Finite], Meta(min_length=1, max_length=MAX_THETA)]
Posterior = Annotated[dict[Id, Probability], Meta(max_length=MAX_ENTRIES)]
Counts = Annotated[dict[Id, Count], Meta(max_length=MAX_ENTRIES)]


@dataclass(frozen=True)
class Bounds:
    """Ranges of the physical fields a service accepts (docs/protocol.md, "Ranges").

    Finiteness alone lets ``1e308`` through, and one such value overflows the arithmetic of
    whoever receives it. Every bound is far outside what a working loop produces and small
    enough that no sum or square a service forms from accepted values can overflow.

    Attributes
    ----------
    heading : |ψ_cmd| ≤ heading [deg]: the scenario's command limit (default 180°).
    state : |x_j| (heading, rate, acceleration) and |z| ≤ state: 100 × the command limit.
    control : |u| ≤ control [V] of the controls asked for (u_i, the fused u: unsaturated, 1e6).
    applied : |u_applied| ≤ applied [V]: the scenario's actuator limit ``u_max``, else 1e6.
    covariance : |P_ij| ≤ covariance: (2 · state)², the spread of two estimates in range.
    loglik_max : ℓ ≤ −½·ln(2πR): the innovation variance S = H P⁻ Hᵀ + R is at least R.
    loglik_min : ℓ ≥ loglik_min: below any innovation in range (ν ≤ 2 · state, S ≥ R).
    """

    heading: float = 180.0
    state: float = 18_000.0
    control: float = 1e6
    applied: float = 1e6
    covariance: float = 4 * 18_000.0**2
    loglik_max: float = math.inf
    loglik_min: float = -1e15

    @classmethod
    def for_scenario(cls, sc: Scenario) -> Bounds:
        """The bounds of a scenario's loop."""
        heading = sc.command_limit
        state = 100.0 * heading
        return cls(heading=heading, state=state,
                   applied=1e6 if sc.u_max is None else sc.u_max,
                   covariance=(2.0 * state) ** 2,
                   loglik_max=-0.5 * math.log(2.0 * math.pi * sc.R))


def _within(path: str, value: float, bound: float, what: str) -> None:
    if not abs(value) <= bound:
        raise _fail(path, f"expected |{what}| <= {bound:g}", value, RejectReason.RANGE)


def _within_vec(path: str, values: tuple[float, ...], bound: float, what: str) -> None:
    if not max(abs(values[0]), abs(values[1]), abs(values[2])) <= bound:  # fast path
        for i, value in enumerate(values):
            _within(f"{path}[{i}]", value, bound, what)


def check_bounds(msg: Message, b: Bounds) -> None:
    """Raise :class:`WireError` (reason ``range``) if a field of ``msg`` is outside ``b``."""
    if isinstance(msg, WorkerReport):  # the services' hot paths: comparisons only, no calls
        (p0, p1, p2), (p3, p4, p5), (p6, p7, p8) = msg.P
        x0, x1, x2 = msg.x
        s, c = b.state, b.covariance
        ok = (b.loglik_min <= msg.loglik <= b.loglik_max and -b.control <= msg.u <= b.control
              and -s <= x0 <= s and -s <= x1 <= s and -s <= x2 <= s
              and -c <= p0 <= c and -c <= p1 <= c and -c <= p2 <= c and -c <= p3 <= c
              and -c <= p4 <= c and -c <= p5 <= c and -c <= p6 <= c and -c <= p7 <= c
              and -c <= p8 <= c)
    elif isinstance(msg, Measurement):
        ok = (msg.t >= 0.0 and -b.state <= msg.z <= b.state
              and -b.applied <= msg.u_applied <= b.applied
              and -b.heading <= msg.psi_cmd <= b.heading)
    else:
        ok = False
    if not ok:
        _check_bounds(msg, b)


def _check_bounds(msg: Message, b: Bounds) -> None:
    """:func:`check_bounds` field by field, naming the first field out of bounds."""
    if isinstance(msg, WorkerReport):
        n = "WorkerReport"
        if not b.loglik_min <= msg.loglik <= b.loglik_max:
            raise _fail(f"{n}.loglik", f"expected loglik in [{b.loglik_min:g}, "
                        f"{b.loglik_max:.6g}] (the Gaussian bound -ln(2 pi R)/2)", msg.loglik,
                        RejectReason.RANGE)
        _within(f"{n}.u", msg.u, b.control, "u")
        _within_vec(f"{n}.x", msg.x, b.state, "x")
        for i in range(3):
            _within_vec(f"{n}.P[{i}]", msg.P[i], b.covariance, "P")
    elif isinstance(msg, Measurement):
        n = "Measurement"
        if msg.t < 0.0:
            raise _fail(f"{n}.t", "expected t >= 0", msg.t, RejectReason.RANGE)
        _within(f"{n}.z", msg.z, b.state, "z")
        _within(f"{n}.u_applied", msg.u_applied, b.applied, "u_applied")
        _within(f"{n}.psi_cmd", msg.psi_cmd, b.heading, "psi_cmd")
    elif isinstance(msg, FusionControl):
        _within("FusionControl.u", msg.u, b.control, "u")
        _within_vec("FusionControl.x", msg.x, b.state, "x")
    elif isinstance(msg, Truth):
        _within_vec("Truth.x", msg.x, b.state, "x")
    elif isinstance(msg, FusionState):
        _within_vec("FusionState.x", msg.x, b.state, "x")
        for i in range(3):
            _within_vec(f"FusionState.P[{i}]", msg.P[i], b.covariance, "P")
    elif isinstance(msg, HeadingCommand):
        _within("HeadingCommand.psi_cmd", msg.psi_cmd, b.heading, "psi_cmd")


# ---------------------------------------------------------------------------------------------
# the rules a type cannot say, checked on the decoded (or converted) wire struct


def _check_mat3(path: str, P: Any) -> None:
    """Symmetric within tolerance, diagonal >= -tolerance (the entries are finite)."""
    (a, b, c), (d, e, f), (g, h, i) = P
    if b == d and c == g and f == h and a >= 0.0 and e >= 0.0 and i >= 0.0:
        return  # exactly symmetric, as every sender that symmetrizes P sends it
    tol = 1e-12 + SYMMETRY_RTOL * max(abs(v) for row in P for v in row)
    for r in range(3):
        if P[r][r] < -tol:
            raise _fail(f"{path}[{r}][{r}]", "expected variance >= 0", P[r][r],
                        RejectReason.RANGE)
        for s in range(r + 1, 3):
            if abs(P[r][s] - P[s][r]) > tol:
                raise _fail(f"{path}[{r}][{s}]", f"expected symmetric (P[{s}][{r}] = "
                            f"{P[s][r]!r})", P[r][s], RejectReason.RANGE)


def _check_posterior(path: str, posterior: Mapping[str, float]) -> None:
    if posterior and abs(math.fsum(posterior.values()) - 1.0) > PROBABILITY_SUM_TOL:
        raise _fail(path, f"expected probabilities summing to 1 (±{PROBABILITY_SUM_TOL:g})",
                    math.fsum(posterior.values()), RejectReason.RANGE)


def _check_distinct(path: str, ids: tuple[str, ...]) -> None:
    if len(set(ids)) != len(ids):
        raise _fail(path, "expected distinct ids", ids, RejectReason.RANGE)


# ---------------------------------------------------------------------------------------------
# messages: a frozen dataclass each (the API), and its wire struct (field order = key order on
# the wire, types and ranges checked by msgspec, optional fields omitted when absent)


class _MeasurementWire(Struct, gc=False):
    v: Version
    run: RunId
    k: Tick
    t: Finite
    z: Finite
    u_applied: Finite
    psi_cmd: Finite


class _TruthWire(Struct, gc=False):
    v: Version
    run: RunId
    k: Tick
    t: Finite
    x: Vec3
    J: Annotated[float, Meta(gt=0.0, le=_FLOAT_MAX)]


class _WorkerReportWire(Struct, gc=False):
    v: Version
    run: RunId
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


class _FusionStateWire(Struct, gc=False):
    v: Version
    run: RunId
    k: Tick
    fid: Id
    x: Vec3
    P: WireMat3
    posterior: Posterior


class _HeadingCommandWire(Struct, omit_defaults=True, gc=False):
    v: Version
    psi_cmd: Finite
    run: RunId | None = None
    t: Finite | None = None
    k: Tick | None = None


class _ProbeWire(Struct, gc=False):
    v: Version
    run: RunId
    n: Tick


class _ReadyWire(Struct, gc=False):
    v: Version
    run: RunId
    n: Tick
    role: Literal["worker", "fusion"]
    id: Id
    heard: Ids


class _Message:
    """Base of the messages: construction validates (:func:`_validating_init`) and keeps the
    wire struct that :meth:`encode` writes."""

    __slots__ = ("__dict__", "_wire")
    _wire: Struct
    _codec: ClassVar[_Codec]

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        out = _encode(self._wire)
        if len(out) > MAX_PAYLOAD_BYTES:
            raise WireError(f"encoded message is {len(out)} bytes > {MAX_PAYLOAD_BYTES}",
                            reason=RejectReason.SIZE)
        return out


_Cls = TypeVar("_Cls", bound=type[_Message])


def _validating_init(cls: _Cls) -> _Cls:
    """Give a message dataclass an ``__init__`` of the same signature that hands its arguments
    to the class's codec as one dict: validated, normalized and set at once (a frozen
    dataclass's own ``__init__`` sets the fields one by one, before any validation)."""
    ns: dict[str, Any] = {"MISSING": dataclasses.MISSING}
    params, lines = [], []
    fields = dataclasses.fields(typing.cast(Any, cls))
    for f in fields:
        if f.default is not dataclasses.MISSING:
            ns[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            ns[f"_f_{f.name}"] = f.default_factory
            params.append(f"{f.name}=MISSING")
            lines.append(f"    if {f.name} is MISSING: {f.name} = _f_{f.name}()\n")
        else:
            params.append(f.name)
    names = [f.name for f in fields]
    exec(f"def __init__(self, {', '.join(params)}):\n" + "".join(lines)
         + f"    self._codec.construct(self, {{{', '.join(f'{n!r}: {n}' for n in names)}}})\n",
         ns)
    ns["__init__"].__qualname__ = f"{cls.__qualname__}.__init__"
    cls.__init__ = ns["__init__"]  # type: ignore[method-assign]
    return cls


@_validating_init
@dataclass(frozen=True)
class Measurement(_Message):
    """``plant/measurement``: the heading measurement z(k) and the control applied before it.

    Attributes
    ----------
    run : run id.
    k : tick index, >= 0.
    t : time of the tick [s], k·dt in simulation.
    z : measured heading z(k) = x1(k) + v(k) [deg].
    u_applied : the control u(k-1) the plant applied over [k-1, k) (0 at k = 0).
    psi_cmd : heading command ψ_cmd(k) in force at tick k [deg].
    """

    run: str
    k: int
    t: float
    z: float
    u_applied: float
    psi_cmd: float
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class Truth(_Message):
    """``plant/truth``: telemetry of the simulated vehicle's true state (never used by control).

    Attributes
    ----------
    run, k, t : as in :class:`Measurement`.
    x : true state [heading deg, rate deg/s, angular acceleration deg/s²].
    J : true moment of inertia in force at tick k (> 0).
    """

    run: str
    k: int
    t: float
    x: tuple[float, float, float]
    J: float
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class WorkerReport(_Message):
    """``worker/<wid>/report``: one hypothesis filter's result for tick k.

    Attributes
    ----------
    run, k : as in :class:`Measurement`.
    wid : the worker (hypothesis) id; equals the ``<wid>`` of the key.
    theta : the hypothesis θ_i, parameter name -> value (e.g. ``{"J": 2560.0, "C": 150.0}``).
    loglik : ℓ_i(k) = -½ (ln(2π S) + ν²/S), the log-likelihood of z(k) under θ_i.
    u : the hypothesis's control u_i(k).
    x : filtered state x̂_i(k|k).
    P : filtered covariance P_i(k|k), 3x3 as 3 rows of 3 floats (row-major, nested).
    """

    run: str
    k: int
    wid: str
    theta: Mapping[str, float] = field(hash=False)
    loglik: float
    u: float
    x: tuple[float, float, float]
    P: Mat3
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class FusionControl(_Message):
    """``fusion/<fid>/control``: the adaptive control u(k) for tick k.

    Attributes
    ----------
    run, k : as in :class:`Measurement`.
    fid : the fusion replica id; equals the ``<fid>`` of the key.
    u : adaptive control u(k) = Σ p_i u_i(k), to be applied over [k, k+1).
    posterior : p_i(k) after z(k) over the hypotheses fused (wid -> p); sums to 1 if non-empty.
    x : fused state estimate x̂(k|k) = Σ p_i x̂_i.
    alive : wids whose liveliness token was present and that reported for tick k (A(k)).
    missing : wids known to the replica that did not contribute to tick k.
    fallback : True when no worker contributed and ``u`` is the documented safe fallback.
    rejected : number of report payloads rejected since the previous control.
    implausible : reports rejected as implausible so far, per worker (omitted when none).
    quarantined : workers out of the bank for lying (omitted when none).
    """

    run: str
    k: int
    fid: str
    u: float
    posterior: Mapping[str, float] = field(hash=False)
    x: tuple[float, float, float]
    alive: tuple[str, ...]
    missing: tuple[str, ...]
    fallback: bool
    rejected: int = 0
    implausible: Mapping[str, int] = field(default_factory=dict, hash=False)
    quarantined: tuple[str, ...] = ()
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class FusionState(_Message):
    """Reply of the ``fusion/<fid>/state`` queryable: the latest fused state, for a hand-off.

    Attributes
    ----------
    run : run id.
    k : the tick of the latest fused state.
    fid : the replying replica.
    x : fused x̂(k|k).
    P : fused P(k|k) = Σ p_i (P_i + (x̂_i - x̂)(x̂_i - x̂)ᵀ), nested 3x3.
    posterior : p_i(k), wid -> p.
    """

    run: str
    k: int
    fid: str
    x: tuple[float, float, float]
    P: Mat3
    posterior: Mapping[str, float] = field(hash=False)
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class HeadingCommand(_Message):
    """``cmd/heading``: an operator's heading command.

    Attributes
    ----------
    psi_cmd : commanded heading [deg].
    run : optional; if present, must match the receiver's run.
    t : optional time stamp of the command [s] (informational).
    k : optional tick from which the command applies; the plant applies it from the next tick
        if absent.
    """

    psi_cmd: float
    run: str | None = None
    t: float | None = None
    k: int | None = None
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class Probe(_Message):
    """``plant/probe``: before tick 0 the plant asks who can hear it (a readiness round trip).

    Attributes
    ----------
    run : run id.
    n : the probe's number, counting from 0.
    """

    run: str
    n: int
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class Ready(_Message):
    """``ready/<role>/<id>``: the answer of a worker or fusion replica to a :class:`Probe`.

    A worker answers on the path its reports take, a replica lists the workers whose answers
    reached it. The plant starts tick 0 once every worker of the bank has answered and every
    replica of the run has heard every worker: then every measurement, report and control
    has a route (each service subscribes to its inputs before it listens for the round trip).

    Attributes
    ----------
    run : run id.
    n : the number of the probe answered.
    role : ``worker`` or ``fusion``; equals the ``<role>`` of the key.
    id : the wid or fid; equals the ``<id>`` of the key.
    heard : (fusion) the wids whose answers reached this replica; empty for a worker.
    """

    run: str
    n: int
    role: str
    id: str
    heard: tuple[str, ...] = ()
    v: int = PROTOCOL_VERSION


Message = (Measurement | Truth | WorkerReport | FusionControl | FusionState | HeadingCommand
           | Probe | Ready)
M = TypeVar("M", Measurement, Truth, WorkerReport, FusionControl, FusionState, HeadingCommand,
            Probe, Ready)


def _check_version(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(f"{name}.v", "expected int protocol version", v, RejectReason.TYPE)
    if v != PROTOCOL_VERSION:
        raise _fail(f"{name}.v", f"unsupported protocol version (this side speaks "
                    f"{PROTOCOL_VERSION})", v, RejectReason.VERSION)


# ---------------------------------------------------------------------------------------------
# the codec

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
    """Construction, decoding and error reporting of one message class."""

    def __init__(self, cls: type[_Message], wire: type[Struct], *,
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

    def construct(self, msg: _Message, values: dict[str, Any]) -> None:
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
                    where, value, hint = f"{where}.{attr}", value[attr], self.hints[attr]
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


# Each check first tests its strings against the known ones (set lookups); only a string
# not seen yet goes through its regex, on the path that names the first bad one.

_RUN_OK: Final = _RUNS.known
_ID_OK: Final = _IDS.known


def _check_measurement(s: Any) -> None:
    if s.run not in _RUN_OK:
        _RUNS.check("Measurement.run", s.run)


def _check_truth(s: Any) -> None:
    if s.run not in _RUN_OK:
        _RUNS.check("Truth.run", s.run)


def _check_report(s: Any) -> None:
    n = "WorkerReport"
    if not (s.run in _RUN_OK and s.wid in _ID_OK and _PARAMS.known.issuperset(s.theta)):
        _RUNS.check(f"{n}.run", s.run)
        _IDS.check(f"{n}.wid", s.wid)
        _PARAMS.check_keys(f"{n}.theta", s.theta)
    _check_mat3(f"{n}.P", s.P)


def _check_control(s: Any) -> None:
    n = "FusionControl"
    if not (s.run in _RUN_OK and s.fid in _ID_OK and _ID_OK.issuperset(s.posterior)
            and _ID_OK.issuperset(s.alive) and _ID_OK.issuperset(s.missing)
            and _ID_OK.issuperset(s.implausible) and _ID_OK.issuperset(s.quarantined)):
        _RUNS.check(f"{n}.run", s.run)
        _IDS.check(f"{n}.fid", s.fid)
        _IDS.check_keys(f"{n}.posterior", s.posterior)
        _IDS.check_all(f"{n}.alive", s.alive)
        _IDS.check_all(f"{n}.missing", s.missing)
        _IDS.check_keys(f"{n}.implausible", s.implausible)
        _IDS.check_all(f"{n}.quarantined", s.quarantined)
    _check_posterior(f"{n}.posterior", s.posterior)
    _check_distinct(f"{n}.alive", s.alive)
    _check_distinct(f"{n}.missing", s.missing)
    if not set(s.alive).isdisjoint(s.missing):
        raise _fail(f"{n}.missing", "expected ids disjoint from alive",
                    sorted(set(s.alive) & set(s.missing)), RejectReason.RANGE)
    _check_distinct(f"{n}.quarantined", s.quarantined)


def _check_state(s: Any) -> None:
    n = "FusionState"
    if not (s.run in _RUN_OK and s.fid in _ID_OK and _ID_OK.issuperset(s.posterior)):
        _RUNS.check(f"{n}.run", s.run)
        _IDS.check(f"{n}.fid", s.fid)
        _IDS.check_keys(f"{n}.posterior", s.posterior)
    _check_mat3(f"{n}.P", s.P)
    _check_posterior(f"{n}.posterior", s.posterior)


def _check_heading(s: Any) -> None:
    if s.run is not None and s.run not in _RUN_OK:
        _RUNS.check("HeadingCommand.run", s.run)


def _check_probe(s: Any) -> None:
    if s.run not in _RUN_OK:
        _RUNS.check("Probe.run", s.run)


def _check_ready(s: Any) -> None:
    if not (s.run in _RUN_OK and s.id in _ID_OK and _ID_OK.issuperset(s.heard)):
        _RUNS.check("Ready.run", s.run)
        _IDS.check("Ready.id", s.id)
        _IDS.check_all("Ready.heard", s.heard)
    _check_distinct("Ready.heard", s.heard)


_MEASUREMENT: Final = _Codec(Measurement, _MeasurementWire, check=_check_measurement)
_TRUTH: Final = _Codec(Truth, _TruthWire, check=_check_truth, arrays=("x",))
_WORKER_REPORT: Final = _Codec(WorkerReport, _WorkerReportWire, check=_check_report,
                               maps=("theta",), arrays=("x", "P"))
_FUSION_CONTROL: Final = _Codec(FusionControl, _FusionControlWire, check=_check_control,
                                maps=("posterior", "implausible"),
                                arrays=("x", "alive", "missing", "quarantined"))
_FUSION_STATE: Final = _Codec(FusionState, _FusionStateWire, check=_check_state,
                              maps=("posterior",), arrays=("x", "P"))
_HEADING_COMMAND: Final = _Codec(HeadingCommand, _HeadingCommandWire, check=_check_heading)
_PROBE: Final = _Codec(Probe, _ProbeWire, check=_check_probe)
_READY: Final = _Codec(Ready, _ReadyWire, check=_check_ready, arrays=("heard",))


# ---------------------------------------------------------------------------------------------
# decoding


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
    """Reject values msgpack can carry but this protocol never uses (bin, ext, timestamps)."""
    stack: list[tuple[str, Any, int]] = [(f"{name}.{k}", v, 1) for k, v in root.items()]
    while stack:
        path, value, depth = stack.pop()
        if not isinstance(value, _ALLOWED):
            raise _fail(path, f"unsupported msgpack type {type(value).__name__}", value,
                        RejectReason.TYPE)
        if isinstance(value, (list, dict)):
            if depth >= MAX_DEPTH:
                raise _fail(path, f"nesting deeper than {MAX_DEPTH}", "...",
                            RejectReason.RANGE)
            items = value.items() if isinstance(value, dict) else enumerate(value)
            stack.extend((f"{path}[{k!r}]", v, depth + 1) for k, v in items)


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


def _expect(name: str, msg: Any, attr: str, expected: Any, reason: RejectReason) -> None:
    if expected is not None and getattr(msg, attr) != expected:
        raise _fail(f"{name}.{attr}", f"expected {expected!r}", getattr(msg, attr), reason)


def _finish(msg: M, run: str | None, k: int | None, bounds: Bounds | None) -> M:
    if run is not None and msg.run is not None and msg.run != run:
        _expect(type(msg).__name__, msg, "run", run, RejectReason.RUN)
    if k is not None:
        _expect(type(msg).__name__, msg, "k", k, RejectReason.MISMATCH)
    if bounds is not None:
        check_bounds(msg, bounds)
    return msg


def decode_measurement(payload: bytes, *, run: str | None = None, k: int | None = None,
                       bounds: Bounds | None = None) -> Measurement:
    """Decode and validate a :class:`Measurement`.

    Parameters
    ----------
    payload
        The received bytes.
    run
        If given, the message's run id must equal it (reason ``run``).
    k
        If given, the message's tick must equal it (reason ``mismatch``).
    bounds
        If given, every physical field must lie within it (reason ``range``); services pass
        their scenario's :meth:`Bounds.for_scenario`.

    Raises
    ------
    WireError
        Naming the first bad field and its value.
    """
    msg: Measurement = _MEASUREMENT.decode(payload)
    return _finish(msg, run, k, bounds)


def decode_truth(payload: bytes, *, run: str | None = None, k: int | None = None,
                 bounds: Bounds | None = None) -> Truth:
    """Decode and validate a :class:`Truth`; see :func:`decode_measurement`."""
    msg: Truth = _TRUTH.decode(payload)
    return _finish(msg, run, k, bounds)


def decode_worker_report(payload: bytes, *, run: str | None = None, k: int | None = None,
                         wid: str | None = None, bounds: Bounds | None = None) -> WorkerReport:
    """Decode and validate a :class:`WorkerReport`.

    ``wid``, if given (the wid of the key it arrived on), must equal the payload's wid
    (reason ``mismatch``); otherwise see :func:`decode_measurement`.
    """
    msg: WorkerReport = _WORKER_REPORT.decode(payload)
    _expect("WorkerReport", msg, "wid", wid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_fusion_control(payload: bytes, *, run: str | None = None, k: int | None = None,
                          fid: str | None = None,
                          bounds: Bounds | None = None) -> FusionControl:
    """Decode and validate a :class:`FusionControl`; ``fid`` as ``wid`` in
    :func:`decode_worker_report`."""
    msg: FusionControl = _FUSION_CONTROL.decode(payload)
    _expect("FusionControl", msg, "fid", fid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_fusion_state(payload: bytes, *, run: str | None = None, k: int | None = None,
                        fid: str | None = None, bounds: Bounds | None = None) -> FusionState:
    """Decode and validate a :class:`FusionState`; see :func:`decode_fusion_control`."""
    msg: FusionState = _FUSION_STATE.decode(payload)
    _expect("FusionState", msg, "fid", fid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_heading_command(payload: bytes, *, run: str | None = None,
                           bounds: Bounds | None = None) -> HeadingCommand:
    """Decode and validate a :class:`HeadingCommand`.

    A command without a ``run`` field is accepted whatever ``run`` is; one with a ``run``
    field must match it.
    """
    msg: HeadingCommand = _HEADING_COMMAND.decode(payload)
    return _finish(msg, run, None, bounds)


def decode_probe(payload: bytes, *, run: str | None = None) -> Probe:
    """Decode and validate a :class:`Probe`."""
    msg: Probe = _PROBE.decode(payload)
    return _finish(msg, run, None, None)


def decode_ready(payload: bytes, *, run: str | None = None, role: str | None = None,
                 id: str | None = None) -> Ready:
    """Decode and validate a :class:`Ready`; ``role`` and ``id``, if given (those of the key),
    must equal the payload's (reason ``mismatch``)."""
    msg: Ready = _READY.decode(payload)
    _expect("Ready", msg, "role", role, RejectReason.MISMATCH)
    _expect("Ready", msg, "id", id, RejectReason.MISMATCH)
    return _finish(msg, run, None, None)


DECODERS: Final[Mapping[KeyKind, Callable[..., Message]]] = MappingProxyType({
    KeyKind.MEASUREMENT: decode_measurement,
    KeyKind.PROGRESS: decode_measurement,
    KeyKind.TRUTH: decode_truth,
    KeyKind.HEADING_CMD: decode_heading_command,
    KeyKind.WORKER_REPORT: decode_worker_report,
    KeyKind.FUSION_CONTROL: decode_fusion_control,
    KeyKind.FUSION_STATE: decode_fusion_state,
    KeyKind.PROBE: decode_probe,
    KeyKind.READY: decode_ready,
})
"""The decoder for the payload on each kind of key (alive keys carry no payload)."""


def decode_any(key: str, payload: bytes, *, run: str | None = None) -> Message:
    """Decode a payload by the kind of key it arrived on (monitor, recorder).

    The wid/fid of the key is checked against the payload's.
    """
    parsed = parse_key(key)
    decoder = DECODERS.get(parsed.kind)
    if decoder is None:
        raise _fail("key", "key carries no message payload", key, RejectReason.KEY)
    if parsed.kind is KeyKind.WORKER_REPORT:
        return decoder(payload, run=run, wid=parsed.id)
    if parsed.kind in (KeyKind.FUSION_CONTROL, KeyKind.FUSION_STATE):
        return decoder(payload, run=run, fid=parsed.id)
    if parsed.kind is KeyKind.READY:
        return decoder(payload, run=run, role=parsed.role, id=parsed.id)
    return decoder(payload, run=run)


# ---------------------------------------------------------------------------------------------
# rejection accounting


class RejectCounter:
    """Thread-safe count of rejected payloads by :class:`RejectReason`.

    Services keep one per input and report it (e.g. ``FusionControl.rejected``).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[RejectReason, int] = {}
        self._last: str | None = None

    def record(self, error: WireError) -> None:
        """Count one rejection."""
        with self._lock:
            self._counts[error.reason] = self._counts.get(error.reason, 0) + 1
            self._last = str(error)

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


def try_decode(decoder: Callable[..., M], payload: bytes, counter: RejectCounter | None = None,
               /, **kwargs: Any) -> M | None:
    """``decoder(payload, **kwargs)``, or None (counted, logged at debug) if it is rejected.

    Never raises for a bad payload; a programming error (wrong keyword) still raises TypeError.
    """
    try:
        return decoder(payload, **kwargs)
    except WireError as exc:
        if counter is not None:
            counter.record(exc)
        log.debug("rejected payload (%s): %s", exc.reason.value, exc)
        return None


def try_decode_replica(decoder: Callable[..., M], key: str, payload: bytes,
                       counter: RejectCounter | None, /, *, run: str | None,
                       bounds: Bounds | None, replicas: Collection[str] | None) -> M | None:
    """A fusion replica's control or state as received on ``key``, or None (counted): the
    key's ``<fid>`` must equal the message's ``fid`` (``mismatch``) and be one of the run's
    ``replicas`` (``admission``; None admits any)."""
    kind = KeyKind.FUSION_CONTROL if decoder is decode_fusion_control else KeyKind.FUSION_STATE
    try:
        fid = _parse_as(key, kind).id
    except WireError as exc:
        if counter is not None:
            counter.record(exc)
        return None
    msg = try_decode(decoder, payload, counter, run=run, fid=fid, bounds=bounds)
    if msg is not None and replicas is not None and fid not in replicas:
        if counter is not None:
            counter.record(WireError(f"{type(msg).__name__}.fid: {fid!r} is not a replica of "
                                     f"this run", reason=RejectReason.ADMISSION))
        return None
    return msg


def decode_many(decoder: Callable[..., M], payloads: Iterable[bytes],
                  counter: RejectCounter | None = None, /, **kwargs: Any) -> list[M]:
    """The accepted messages among ``payloads`` (rejections counted), in order."""
    out: list[M] = []
    for payload in payloads:
        msg = try_decode(decoder, payload, counter, **kwargs)
        if msg is not None:
            out.append(msg)
    return out
