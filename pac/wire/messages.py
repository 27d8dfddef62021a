"""The messages (docs/protocol.md §6): one frozen dataclass each, the API every service, test
and observer builds and reads, with the rules a type cannot say (docs/protocol.md §8: P
symmetric, a posterior summing to 1, distinct ids, id syntax).

Constructing a message validates every field through its codec (:mod:`pac.wire.codec`: types
and ranges) and its rules here, so a sender can never publish garbage; ``encode()`` returns
its msgpack bytes. The physical ranges a service accepts are :mod:`pac.wire.bounds`, decoding
with a receiver's expectations is :mod:`pac.wire.decode`.

Timing convention (docs/protocol.md §3, docs/architecture.md §4): at tick k the plant measures
z(k) and reports ``u_applied = u(k-1)``, the control it applied over [k-1, k); control u(k) is
applied over [k, k+1).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, TypeVar

from msgspec import Struct

from pac.core import moving
from pac.wire.codec import (
    MAX_PAYLOAD_BYTES,
    PROTOCOL_VERSION,
    BankMove,
    BankSlot,
    BankSnapshot,
    _BankWire,
    _Codec,
    _encode,
    _FusionControlWire,
    _FusionStateWire,
    _HeadingCommandWire,
    _MeasurementWire,
    _ProbeWire,
    _ReadyWire,
    _TruthWire,
    _WorkerReportWire,
)
from pac.wire.ids import _IDS, _PARAMS, _RUNS
from pac.wire.rejects import RejectReason, WireError, _fail

PROBABILITY_SUM_TOL: Final = 1e-6
"""A non-empty posterior must sum to 1 within this tolerance."""
SYMMETRY_RTOL: Final = 1e-6
"""P must satisfy |P_ij - P_ji| <= 1e-12 + SYMMETRY_RTOL * max|P|."""

NEWCOMER_WAIT_S: Final = 10.0
"""In lockstep a replica that decided a move at tick k holds u(k) until the newcomer's
liveliness token is up, at most this long [s]; the plant waits as long for u(k) once it has
the :class:`Bank` of that move (docs/protocol.md §6.9)."""

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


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

    @property
    def wire_form(self) -> Struct:
        """The validated msgspec struct that :meth:`encode` writes (fields in wire order,
        optional ones omitted when absent), e.g. for another encoding of the same fields."""
        return self._wire

    @classmethod
    def wire_type(cls) -> type[Struct]:
        """The msgspec struct type of this message's wire form: its types and ranges
        (``msgspec.json.schema(cls.wire_type())`` is its JSON Schema)."""
        return cls._codec.wire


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
    epoch : the plant start's epoch, drawn at random when the plant starts (docs/protocol.md
        §4.3); a message of another epoch belongs to another run of the loop.
    k : tick index, >= 0.
    t : time of the tick [s], k·dt in simulation.
    z : measured heading z(k) = x1(k) + v(k) [deg].
    u_applied : the control u(k-1) the plant applied over [k-1, k) (0 at k = 0).
    psi_cmd : heading command ψ_cmd(k) in force at tick k [deg].
    """

    run: str
    epoch: int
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
    run, epoch, k, t : as in :class:`Measurement`.
    x : true state [heading deg, rate deg/s, angular acceleration deg/s²].
    J : true moment of inertia in force at tick k (> 0).
    """

    run: str
    epoch: int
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
    run, epoch, k : as in :class:`Measurement`; ``epoch`` that of the measurement filtered.
    wid : the worker (hypothesis) id; equals the ``<wid>`` of the key.
    theta : the hypothesis θ_i, parameter name -> value (e.g. ``{"J": 2560.0, "C": 150.0}``).
    loglik : ℓ_i(k) = -½ (ln(2π S) + ν²/S), the log-likelihood of z(k) under θ_i.
    u : the hypothesis's control u_i(k).
    x : filtered state x̂_i(k|k).
    P : filtered covariance P_i(k|k), 3x3 as 3 rows of 3 floats (row-major, nested).
    """

    run: str
    epoch: int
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
    run, epoch, k : as in :class:`Measurement`; ``epoch`` that of the reports fused.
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
    readopted : times this replica re-adopted a peer's state after it fell behind
        (docs/protocol.md §8.1; omitted when 0).
    """

    run: str
    epoch: int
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
    readopted: int = 0
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class FusionState(_Message):
    """Reply of the ``fusion/<fid>/state`` queryable: the latest fused state, for a hand-off.

    Attributes
    ----------
    run : run id.
    epoch : the epoch of the tick fused.
    k : the tick of the latest fused state.
    fid : the replying replica.
    x : fused x̂(k|k).
    P : fused P(k|k) = Σ p_i (P_i + (x̂_i - x̂)(x̂_i - x̂)ᵀ), nested 3x3.
    posterior : p_i(k), wid -> p.
    bank : (a moving bank only) the bank for tick k + 1 and the rule's memory, so that a
        replica adopting this state continues the same bank (None: a fixed bank).
    """

    run: str
    epoch: int
    k: int
    fid: str
    x: tuple[float, float, float]
    P: Mat3
    posterior: Mapping[str, float] = field(hash=False)
    bank: BankSnapshot | None = None
    v: int = PROTOCOL_VERSION


@_validating_init
@dataclass(frozen=True)
class Bank(_Message):
    """``fusion/<fid>/bank``: a replica's moving bank, from tick ``k`` on (docs/protocol.md §6.9).

    Attributes
    ----------
    run : run id.
    epoch : the epoch of the tick the replica fused last.
    k : the first tick this bank applies to.
    fid : the publishing replica; equals the ``<fid>`` of the key.
    slots : the running hypotheses (:class:`BankSlot`: id, J, C) in slot order.
    leader, streak, added : the rule's memory (:class:`pac.core.moving.BankState`).
    move : the last move, decided at tick ``move.k`` = k − 1 (None: the bank at the start).
    """

    run: str
    epoch: int
    k: int
    fid: str
    slots: tuple[BankSlot, ...]
    leader: int
    streak: int
    added: int
    move: BankMove | None = None
    v: int = PROTOCOL_VERSION

    @property
    def state(self) -> moving.BankState:
        """The bank as the rule's :class:`pac.core.moving.BankState`."""
        return moving.BankState(tuple(moving.Slot(s.id, s.J, s.C) for s in self.slots),
                                self.leader, self.streak, self.added)


def bank_snapshot(state: moving.BankState) -> BankSnapshot:
    """The wire form of a :class:`pac.core.moving.BankState`."""
    return BankSnapshot(slots=tuple(bank_slot(s) for s in state.slots), leader=state.leader,
                        streak=state.streak, added=state.added)


def bank_state(snapshot: BankSnapshot) -> moving.BankState:
    """The :class:`pac.core.moving.BankState` of a wire snapshot."""
    return moving.BankState(tuple(moving.Slot(s.id, s.J, s.C) for s in snapshot.slots),
                            snapshot.leader, snapshot.streak, snapshot.added)


def core_move(move: BankMove) -> moving.Move:
    """The :class:`pac.core.moving.Move` of a wire move."""
    return moving.Move(k=move.k, index=move.index, kind=move.kind,
                       added=moving.Slot(move.added.id, move.added.J, move.added.C),
                       retired=moving.Slot(move.retired.id, move.retired.J, move.retired.C))


def bank_slot(slot: moving.Slot) -> BankSlot:
    """The wire form of a :class:`pac.core.moving.Slot`."""
    return BankSlot(id=slot.id, J=float(slot.J), C=float(slot.C))


def bank_move(move: moving.Move) -> BankMove:
    """The wire form of a :class:`pac.core.moving.Move`."""
    return BankMove(k=move.k, kind=move.kind, index=move.index, added=bank_slot(move.added),
                    retired=bank_slot(move.retired))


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
    epoch : the plant's epoch, as in :class:`Measurement`.
    n : the probe's number, counting from 0.
    unheard : the bank's workers that a replica which answered this epoch's probes does not
        list as heard (its latest :attr:`Ready.heard`), sorted; omitted when none. A worker
        listed here for long re-opens its session (docs/protocol.md §7, "An unheard worker").
    """

    run: str
    epoch: int
    n: int
    unheard: tuple[str, ...] = ()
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
    epoch : the epoch of the probe answered.
    n : the number of the probe answered.
    role : ``worker`` or ``fusion``; equals the ``<role>`` of the key.
    id : the wid or fid; equals the ``<id>`` of the key (a worker whose keys carry its slot:
        the slot key id ``s<index>``, docs/protocol.md §6.9).
    heard : (fusion) the worker key ids whose answers reached this replica; empty for a
        worker.
    wid : (a worker whose keys carry its slot) the hypothesis it runs, by which fusion tells
        a slot's newcomer from the worker it replaces; omitted otherwise.
    """

    run: str
    epoch: int
    n: int
    role: str
    id: str
    heard: tuple[str, ...] = ()
    wid: str | None = None
    v: int = PROTOCOL_VERSION


Message = (Measurement | Truth | WorkerReport | FusionControl | FusionState | HeadingCommand
           | Probe | Ready | Bank)
M = TypeVar("M", Measurement, Truth, WorkerReport, FusionControl, FusionState, HeadingCommand,
            Probe, Ready, Bank)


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
    if s.bank is not None:
        _check_slots(f"{n}.bank", s.bank.slots, s.bank.leader)


def _check_slots(path: str, slots: tuple[Any, ...], leader: int) -> None:
    """Slot ids of id syntax and distinct; the leader one of the slots (or -1)."""
    ids = tuple(slot.id for slot in slots)
    if not _ID_OK.issuperset(ids):
        for i, wid in enumerate(ids):
            _IDS.check(f"{path}.slots[{i}].id", wid)
    _check_distinct(f"{path}.slots", ids)
    if leader >= len(slots):
        raise _fail(f"{path}.leader", f"expected a slot index < {len(slots)} or -1", leader,
                    RejectReason.RANGE)


def _check_bank(s: Any) -> None:
    n = "Bank"
    if not (s.run in _RUN_OK and s.fid in _ID_OK):
        _RUNS.check(f"{n}.run", s.run)
        _IDS.check(f"{n}.fid", s.fid)
    _check_slots(n, s.slots, s.leader)
    if s.move is not None:
        mv = s.move
        for what in ("added", "retired"):
            _IDS.check(f"{n}.move.{what}.id", getattr(mv, what).id)
        if mv.index >= len(s.slots):
            raise _fail(f"{n}.move.index", f"expected a slot index < {len(s.slots)}",
                        mv.index, RejectReason.RANGE)
        if mv.k >= s.k:
            raise _fail(f"{n}.move.k", f"expected a tick before k = {s.k}", mv.k,
                        RejectReason.RANGE)


def _check_heading(s: Any) -> None:
    if s.run is not None and s.run not in _RUN_OK:
        _RUNS.check("HeadingCommand.run", s.run)


def _check_probe(s: Any) -> None:
    if not (s.run in _RUN_OK and _ID_OK.issuperset(s.unheard)):
        _RUNS.check("Probe.run", s.run)
        _IDS.check_all("Probe.unheard", s.unheard)
    _check_distinct("Probe.unheard", s.unheard)


def _check_ready(s: Any) -> None:
    if not (s.run in _RUN_OK and s.id in _ID_OK and _ID_OK.issuperset(s.heard)):
        _RUNS.check("Ready.run", s.run)
        _IDS.check("Ready.id", s.id)
        _IDS.check_all("Ready.heard", s.heard)
    if s.wid is not None and s.wid not in _ID_OK:
        _IDS.check("Ready.wid", s.wid)
    _check_distinct("Ready.heard", s.heard)


# each message class bound to its wire struct and rules: its codec (the codec sets cls._codec)
_MEASUREMENT: Final = _Codec(Measurement, _MeasurementWire, check=_check_measurement)
_TRUTH: Final = _Codec(Truth, _TruthWire, check=_check_truth, arrays=("x",))
_WORKER_REPORT: Final = _Codec(WorkerReport, _WorkerReportWire, check=_check_report,
                               maps=("theta",), arrays=("x", "P"))
_FUSION_CONTROL: Final = _Codec(FusionControl, _FusionControlWire, check=_check_control,
                                maps=("posterior", "implausible"),
                                arrays=("x", "alive", "missing", "quarantined"))
_FUSION_STATE: Final = _Codec(FusionState, _FusionStateWire, check=_check_state,
                              maps=("posterior",), arrays=("x", "P"))
_BANK: Final = _Codec(Bank, _BankWire, check=_check_bank, arrays=("slots",))
_HEADING_COMMAND: Final = _Codec(HeadingCommand, _HeadingCommandWire, check=_check_heading)
_PROBE: Final = _Codec(Probe, _ProbeWire, check=_check_probe, arrays=("unheard",))
_READY: Final = _Codec(Ready, _ReadyWire, check=_check_ready, arrays=("heard",))
