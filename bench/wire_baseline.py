"""The Python codec of pac.wire before msgspec, kept only as the baseline of bench_wire.py.

A verbatim copy of its messages, validators and decoders (same rules, same bytes); nothing in
pac, the services or the tests imports it.
"""

from __future__ import annotations

import logging
import math
import numbers
import re
import threading
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Final, TypeVar

import msgpack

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

_ID_RE: Final = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
_RUN_RE: Final = re.compile(r"[!-~]{1,128}")
_PARAM_RE: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")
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


def _check_id(path: str, value: Any) -> str:
    """An id usable as one key chunk: 1-64 chars of [A-Za-z0-9_.-], not starting with . or -."""
    if not isinstance(value, str):
        raise _fail(path, "expected str id", value, RejectReason.TYPE)
    if not _ID_RE.fullmatch(value):
        raise _fail(path, "expected id matching [A-Za-z0-9_][A-Za-z0-9_.-]{0,63}", value,
                    RejectReason.RANGE)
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
# field validators: each returns the normalized value or raises WireError naming the path


def _plain(value: Any) -> Any:
    """numpy scalars/arrays -> Python objects; everything else unchanged."""
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) and not isinstance(value, (list, tuple)) else value


def _float(path: str, value: Any) -> float:
    value = _plain(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _fail(path, "expected float", value, RejectReason.TYPE)
    try:
        out = float(value)
    except OverflowError:
        raise _fail(path, "expected finite float", value, RejectReason.NONFINITE) from None
    if not math.isfinite(out):
        raise _fail(path, "expected finite float", value, RejectReason.NONFINITE)
    return out


def _int(path: str, value: Any, lo: int, hi: int) -> int:
    value = _plain(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _fail(path, "expected int", value, RejectReason.TYPE)
    out = int(value)
    if not lo <= out <= hi:
        raise _fail(path, f"expected int in [{lo}, {hi}]", value, RejectReason.RANGE)
    return out


def _tick(path: str, value: Any) -> int:
    return _int(path, value, 0, MAX_TICK)


def _bool(path: str, value: Any) -> bool:
    value = _plain(value)
    if not isinstance(value, bool):
        raise _fail(path, "expected bool", value, RejectReason.TYPE)
    return value


def _run(path: str, value: Any) -> str:
    if not isinstance(value, str):
        raise _fail(path, "expected str run id", value, RejectReason.TYPE)
    if not _RUN_RE.fullmatch(value):
        raise _fail(path, "expected 1-128 printable non-space ASCII chars", value,
                    RejectReason.RANGE)
    return value


def _seq(path: str, value: Any) -> list[Any] | tuple[Any, ...]:
    value = _plain(value)
    if not isinstance(value, (list, tuple)):
        raise _fail(path, "expected array", value, RejectReason.TYPE)
    return value


def _vec3(path: str, value: Any) -> tuple[float, float, float]:
    seq = _seq(path, value)
    if len(seq) != 3:
        raise _fail(path, "expected array of 3 floats", value, RejectReason.RANGE)
    return (_float(f"{path}[0]", seq[0]), _float(f"{path}[1]", seq[1]),
            _float(f"{path}[2]", seq[2]))


Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _mat3(path: str, value: Any) -> Mat3:
    """A 3x3 covariance: nested rows, finite, symmetric within tolerance, diagonal >= 0."""
    seq = _seq(path, value)
    if len(seq) != 3:
        raise _fail(path, "expected 3x3 nested array (3 rows of 3 floats)", value,
                    RejectReason.RANGE)
    rows = (_vec3(f"{path}[0]", seq[0]), _vec3(f"{path}[1]", seq[1]),
            _vec3(f"{path}[2]", seq[2]))
    scale = max(abs(e) for row in rows for e in row)
    tol = 1e-12 + SYMMETRY_RTOL * scale
    for i in range(3):
        if rows[i][i] < -tol:
            raise _fail(f"{path}[{i}][{i}]", "expected variance >= 0", rows[i][i],
                        RejectReason.RANGE)
        for j in range(i + 1, 3):
            if abs(rows[i][j] - rows[j][i]) > tol:
                raise _fail(f"{path}[{i}][{j}]", f"expected symmetric (P[{j}][{i}] = "
                            f"{rows[j][i]!r})", rows[i][j], RejectReason.RANGE)
    return rows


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


def _map(path: str, value: Any) -> Mapping[Any, Any]:
    if not isinstance(value, Mapping):
        raise _fail(path, "expected map", value, RejectReason.TYPE)
    return value


def _theta(path: str, value: Any) -> Mapping[str, float]:
    m = _map(path, value)
    if not 1 <= len(m) <= MAX_THETA:
        raise _fail(path, f"expected 1..{MAX_THETA} parameters", value, RejectReason.RANGE)
    out: dict[str, float] = {}
    for name, p in m.items():
        if not isinstance(name, str) or not _PARAM_RE.fullmatch(name):
            raise _fail(f"{path} key", "expected parameter name [A-Za-z_][A-Za-z0-9_]{0,31}",
                        name, RejectReason.RANGE)
        out[name] = _float(f"{path}[{name!r}]", p)
    return MappingProxyType(out)


def _posterior(path: str, value: Any) -> Mapping[str, float]:
    m = _map(path, value)
    if len(m) > MAX_ENTRIES:
        raise _fail(path, f"expected at most {MAX_ENTRIES} entries", f"{len(m)} entries",
                    RejectReason.RANGE)
    out: dict[str, float] = {}
    for wid, p in m.items():
        _check_id(f"{path} key", wid)
        prob = _float(f"{path}[{wid!r}]", p)
        if not 0.0 <= prob <= 1.0:
            raise _fail(f"{path}[{wid!r}]", "expected probability in [0, 1]", prob,
                        RejectReason.RANGE)
        out[wid] = prob
    if out and abs(math.fsum(out.values()) - 1.0) > PROBABILITY_SUM_TOL:
        raise _fail(path, f"expected probabilities summing to 1 (±{PROBABILITY_SUM_TOL:g})",
                    math.fsum(out.values()), RejectReason.RANGE)
    return MappingProxyType(out)


def _counts(path: str, value: Any) -> Mapping[str, int]:
    m = _map(path, value)
    if len(m) > MAX_ENTRIES:
        raise _fail(path, f"expected at most {MAX_ENTRIES} entries", f"{len(m)} entries",
                    RejectReason.RANGE)
    return MappingProxyType({_check_id(f"{path} key", wid): _int(f"{path}[{wid!r}]", c, 0,
                                                                  2**63 - 1)
                             for wid, c in m.items()})


def _ids(path: str, value: Any) -> tuple[str, ...]:
    seq = _seq(path, value)
    if len(seq) > MAX_ENTRIES:
        raise _fail(path, f"expected at most {MAX_ENTRIES} ids", f"{len(seq)} ids",
                    RejectReason.RANGE)
    out = tuple(_check_id(f"{path}[{i}]", e) for i, e in enumerate(seq))
    if len(set(out)) != len(out):
        raise _fail(path, "expected distinct ids", value, RejectReason.RANGE)
    return out


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------------------------------
# messages


def _encode(fields: dict[str, Any]) -> bytes:
    out: bytes = msgpack.packb(fields, use_bin_type=True, use_single_float=False)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise WireError(f"encoded message is {len(out)} bytes > {MAX_PAYLOAD_BYTES}",
                        reason=RejectReason.SIZE)
    return out


@dataclass(frozen=True)
class Measurement:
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

    def __post_init__(self) -> None:
        n = "Measurement"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "k", _tick(f"{n}.k", self.k))
        _set(self, "t", _float(f"{n}.t", self.t))
        _set(self, "z", _float(f"{n}.z", self.z))
        _set(self, "u_applied", _float(f"{n}.u_applied", self.u_applied))
        _set(self, "psi_cmd", _float(f"{n}.psi_cmd", self.psi_cmd))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "k": self.k, "t": self.t, "z": self.z,
                        "u_applied": self.u_applied, "psi_cmd": self.psi_cmd})


@dataclass(frozen=True)
class Truth:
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

    def __post_init__(self) -> None:
        n = "Truth"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "k", _tick(f"{n}.k", self.k))
        _set(self, "t", _float(f"{n}.t", self.t))
        _set(self, "x", _vec3(f"{n}.x", self.x))
        J = _float(f"{n}.J", self.J)
        if J <= 0.0:
            raise _fail(f"{n}.J", "expected J > 0", J, RejectReason.RANGE)
        _set(self, "J", J)
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "k": self.k, "t": self.t,
                        "x": list(self.x), "J": self.J})


@dataclass(frozen=True)
class WorkerReport:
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

    def __post_init__(self) -> None:
        n = "WorkerReport"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "k", _tick(f"{n}.k", self.k))
        _set(self, "wid", _check_id(f"{n}.wid", self.wid))
        _set(self, "theta", _theta(f"{n}.theta", self.theta))
        _set(self, "loglik", _float(f"{n}.loglik", self.loglik))
        _set(self, "u", _float(f"{n}.u", self.u))
        _set(self, "x", _vec3(f"{n}.x", self.x))
        _set(self, "P", _mat3(f"{n}.P", self.P))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "k": self.k, "wid": self.wid,
                        "theta": dict(self.theta), "loglik": self.loglik, "u": self.u,
                        "x": list(self.x), "P": [list(r) for r in self.P]})


@dataclass(frozen=True)
class FusionControl:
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

    def __post_init__(self) -> None:
        n = "FusionControl"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "k", _tick(f"{n}.k", self.k))
        _set(self, "fid", _check_id(f"{n}.fid", self.fid))
        _set(self, "u", _float(f"{n}.u", self.u))
        _set(self, "posterior", _posterior(f"{n}.posterior", self.posterior))
        _set(self, "x", _vec3(f"{n}.x", self.x))
        _set(self, "alive", _ids(f"{n}.alive", self.alive))
        _set(self, "missing", _ids(f"{n}.missing", self.missing))
        both = sorted(set(self.alive) & set(self.missing))
        if both:
            raise _fail(f"{n}.missing", "expected ids disjoint from alive", both,
                        RejectReason.RANGE)
        _set(self, "fallback", _bool(f"{n}.fallback", self.fallback))
        _set(self, "rejected", _int(f"{n}.rejected", self.rejected, 0, 2**63 - 1))
        _set(self, "implausible", _counts(f"{n}.implausible", self.implausible))
        _set(self, "quarantined", _ids(f"{n}.quarantined", self.quarantined))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message (``implausible``, ``quarantined`` only if any)."""
        out = {"v": self.v, "run": self.run, "k": self.k, "fid": self.fid,
               "u": self.u, "posterior": dict(self.posterior), "x": list(self.x),
               "alive": list(self.alive), "missing": list(self.missing),
               "fallback": self.fallback, "rejected": self.rejected}
        if self.implausible:
            out["implausible"] = dict(self.implausible)
        if self.quarantined:
            out["quarantined"] = list(self.quarantined)
        return _encode(out)


@dataclass(frozen=True)
class FusionState:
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

    def __post_init__(self) -> None:
        n = "FusionState"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "k", _tick(f"{n}.k", self.k))
        _set(self, "fid", _check_id(f"{n}.fid", self.fid))
        _set(self, "x", _vec3(f"{n}.x", self.x))
        _set(self, "P", _mat3(f"{n}.P", self.P))
        _set(self, "posterior", _posterior(f"{n}.posterior", self.posterior))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "k": self.k, "fid": self.fid,
                        "x": list(self.x), "P": [list(r) for r in self.P],
                        "posterior": dict(self.posterior)})


@dataclass(frozen=True)
class HeadingCommand:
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

    def __post_init__(self) -> None:
        n = "HeadingCommand"
        _set(self, "psi_cmd", _float(f"{n}.psi_cmd", self.psi_cmd))
        if self.run is not None:
            _set(self, "run", _run(f"{n}.run", self.run))
        if self.t is not None:
            _set(self, "t", _float(f"{n}.t", self.t))
        if self.k is not None:
            _set(self, "k", _tick(f"{n}.k", self.k))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message (absent optional fields are omitted)."""
        out: dict[str, Any] = {"v": self.v, "psi_cmd": self.psi_cmd}
        for name in ("run", "t", "k"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return _encode(out)


@dataclass(frozen=True)
class Probe:
    """``plant/probe``: before tick 0 the plant asks who can hear it (a readiness round trip).

    Attributes
    ----------
    run : run id.
    n : the probe's number, counting from 0.
    """

    run: str
    n: int
    v: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        _set(self, "run", _run("Probe.run", self.run))
        _set(self, "n", _int("Probe.n", self.n, 0, MAX_TICK))
        _check_version("Probe", self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "n": self.n})


@dataclass(frozen=True)
class Ready:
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

    def __post_init__(self) -> None:
        n = "Ready"
        _set(self, "run", _run(f"{n}.run", self.run))
        _set(self, "n", _int(f"{n}.n", self.n, 0, MAX_TICK))
        if self.role not in (ROLE_WORKER, ROLE_FUSION):
            raise _fail(f"{n}.role", "expected 'worker' or 'fusion'", self.role,
                        RejectReason.RANGE)
        _set(self, "id", _check_id(f"{n}.id", self.id))
        _set(self, "heard", _ids(f"{n}.heard", self.heard))
        _check_version(n, self.v)

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return _encode({"v": self.v, "run": self.run, "n": self.n, "role": self.role,
                        "id": self.id, "heard": list(self.heard)})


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
    """Bytes -> validated top-level map with a supported version."""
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


def _get(name: str, m: Mapping[str, Any], key: str) -> Any:
    if key not in m:
        raise WireError(f"{name}.{key}: required field missing", field=f"{name}.{key}",
                        reason=RejectReason.MISSING)
    return m[key]


def _opt(m: Mapping[str, Any], key: str) -> Any:
    return m.get(key)


def _expect(name: str, msg: Any, attr: str, expected: Any, reason: RejectReason) -> None:
    if expected is not None and getattr(msg, attr) != expected:
        raise _fail(f"{name}.{attr}", f"expected {expected!r}", getattr(msg, attr), reason)


def _finish(msg: M, run: str | None, k: int | None, bounds: Bounds | None) -> M:
    name = type(msg).__name__
    if run is not None and msg.run is not None:
        _expect(name, msg, "run", run, RejectReason.RUN)
    _expect(name, msg, "k", k, RejectReason.MISMATCH)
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
    n = "Measurement"
    m = _unpack(n, payload)
    msg = Measurement(run=_get(n, m, "run"), k=_get(n, m, "k"), t=_get(n, m, "t"),
                      z=_get(n, m, "z"), u_applied=_get(n, m, "u_applied"),
                      psi_cmd=_get(n, m, "psi_cmd"), v=m["v"])
    return _finish(msg, run, k, bounds)


def decode_truth(payload: bytes, *, run: str | None = None, k: int | None = None,
                 bounds: Bounds | None = None) -> Truth:
    """Decode and validate a :class:`Truth`; see :func:`decode_measurement`."""
    n = "Truth"
    m = _unpack(n, payload)
    msg = Truth(run=_get(n, m, "run"), k=_get(n, m, "k"), t=_get(n, m, "t"),
                x=_get(n, m, "x"), J=_get(n, m, "J"), v=m["v"])
    return _finish(msg, run, k, bounds)


def decode_worker_report(payload: bytes, *, run: str | None = None, k: int | None = None,
                         wid: str | None = None, bounds: Bounds | None = None) -> WorkerReport:
    """Decode and validate a :class:`WorkerReport`.

    ``wid``, if given (the wid of the key it arrived on), must equal the payload's wid
    (reason ``mismatch``); otherwise see :func:`decode_measurement`.
    """
    n = "WorkerReport"
    m = _unpack(n, payload)
    msg = WorkerReport(run=_get(n, m, "run"), k=_get(n, m, "k"), wid=_get(n, m, "wid"),
                       theta=_get(n, m, "theta"), loglik=_get(n, m, "loglik"),
                       u=_get(n, m, "u"), x=_get(n, m, "x"), P=_get(n, m, "P"), v=m["v"])
    _expect(n, msg, "wid", wid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_fusion_control(payload: bytes, *, run: str | None = None, k: int | None = None,
                          fid: str | None = None,
                          bounds: Bounds | None = None) -> FusionControl:
    """Decode and validate a :class:`FusionControl`; ``fid`` as ``wid`` in
    :func:`decode_worker_report`."""
    n = "FusionControl"
    m = _unpack(n, payload)
    msg = FusionControl(run=_get(n, m, "run"), k=_get(n, m, "k"), fid=_get(n, m, "fid"),
                        u=_get(n, m, "u"), posterior=_get(n, m, "posterior"),
                        x=_get(n, m, "x"), alive=_get(n, m, "alive"),
                        missing=_get(n, m, "missing"), fallback=_get(n, m, "fallback"),
                        rejected=_get(n, m, "rejected"), implausible=m.get("implausible", {}),
                        quarantined=m.get("quarantined", ()), v=m["v"])
    _expect(n, msg, "fid", fid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_fusion_state(payload: bytes, *, run: str | None = None, k: int | None = None,
                        fid: str | None = None, bounds: Bounds | None = None) -> FusionState:
    """Decode and validate a :class:`FusionState`; see :func:`decode_fusion_control`."""
    n = "FusionState"
    m = _unpack(n, payload)
    msg = FusionState(run=_get(n, m, "run"), k=_get(n, m, "k"), fid=_get(n, m, "fid"),
                      x=_get(n, m, "x"), P=_get(n, m, "P"),
                      posterior=_get(n, m, "posterior"), v=m["v"])
    _expect(n, msg, "fid", fid, RejectReason.MISMATCH)
    return _finish(msg, run, k, bounds)


def decode_heading_command(payload: bytes, *, run: str | None = None,
                           bounds: Bounds | None = None) -> HeadingCommand:
    """Decode and validate a :class:`HeadingCommand`.

    A command without a ``run`` field is accepted whatever ``run`` is; one with a ``run``
    field must match it.
    """
    n = "HeadingCommand"
    m = _unpack(n, payload)
    msg = HeadingCommand(psi_cmd=_get(n, m, "psi_cmd"), run=_opt(m, "run"), t=_opt(m, "t"),
                         k=_opt(m, "k"), v=m["v"])
    return _finish(msg, run, None, bounds)


def decode_probe(payload: bytes, *, run: str | None = None) -> Probe:
    """Decode and validate a :class:`Probe`."""
    m = _unpack("Probe", payload)
    return _finish(Probe(run=_get("Probe", m, "run"), n=_get("Probe", m, "n"), v=m["v"]),
                   run, None, None)


def decode_ready(payload: bytes, *, run: str | None = None, role: str | None = None,
                 id: str | None = None) -> Ready:
    """Decode and validate a :class:`Ready`; ``role`` and ``id``, if given (those of the key),
    must equal the payload's (reason ``mismatch``)."""
    n = "Ready"
    m = _unpack(n, payload)
    msg = Ready(run=_get(n, m, "run"), n=_get(n, m, "n"), role=_get(n, m, "role"),
                id=_get(n, m, "id"), heard=_get(n, m, "heard"), v=m["v"])
    _expect(n, msg, "role", role, RejectReason.MISMATCH)
    _expect(n, msg, "id", id, RejectReason.MISMATCH)
    return _finish(msg, run, None, None)


DECODERS: Final[Mapping[KeyKind, Callable[..., Message]]] = MappingProxyType({
    KeyKind.MEASUREMENT: decode_measurement,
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
