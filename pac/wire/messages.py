"""The messages (docs/protocol.md §6): one frozen msgspec struct each, the API every service,
test and observer builds and reads. The annotations are the wire's types and ranges
(:mod:`pac.wire.codec`), ``_check`` the rules a type cannot say (docs/protocol.md §8: P
symmetric, a posterior summing to 1, distinct ids, id syntax); the field order is the key
order on the wire, after ``v``.

Constructing a message validates every field as a receiver does (:class:`WireMessage`), so a
sender can never publish garbage; ``encode()`` returns its msgpack bytes. The physical ranges
a service accepts are :mod:`pac.wire.bounds`, decoding with a receiver's expectations is
:mod:`pac.wire.decode`.

Timing convention (docs/protocol.md §3, docs/architecture.md §4): at tick k the plant measures
z(k) and reports ``u_applied = u(k-1)``, the control it applied over [k-1, k); control u(k) is
applied over [k, k+1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Final, Literal, TypeVar

from msgspec import Meta, Struct, field

from pac.core import moving
from pac.wire.codec import (
    MAX_ENTRIES,
    MAX_VALUES,
    Count,
    Counts,
    Covariance,
    Epoch,
    Finite,
    Id,
    Ids,
    Leader,
    OutputVector,
    PositiveTheta,
    Posterior,
    RunId,
    SlotIndex,
    StateVector,
    Theta,
    Tick,
    WireMessage,
)
from pac.wire.ids import _IDS, _PARAMS, _RUNS
from pac.wire.rejects import RejectReason, _fail

PROBABILITY_SUM_TOL: Final = 1e-6
"""A non-empty posterior must sum to 1 within this tolerance."""
SYMMETRY_RTOL: Final = 1e-6
"""P must satisfy |P_ij - P_ji| <= 1e-12 + SYMMETRY_RTOL * max|P|."""

NEWCOMER_WAIT_S: Final = 10.0
"""In lockstep a replica that decided a move at tick k holds u(k) until the newcomer's
liveliness token is up, at most this long [s]; the plant waits as long for u(k) once it has
the :class:`Bank` of that move (docs/protocol.md §6.9)."""

_RUN_OK: Final = _RUNS.known
_ID_OK: Final = _IDS.known
# Each rule first tests its strings against the known ones (set lookups); only a string not
# seen yet goes through its regex, on the path that names the first bad one.


class Measurement(WireMessage, frozen=True, gc=False):
    """``plant/measurement``: the measurement z(k) and the control applied before it.

    Attributes
    ----------
    run : run id.
    epoch : the plant start's epoch, drawn at random when the plant starts (docs/protocol.md
        §4.3); a message of another epoch belongs to another run of the loop.
    k : tick index, >= 0.
    t : time of the tick [s], k·dt in simulation.
    z : the measurement z(k) = H x(k) + v(k): a number for a model of one output (the
        paper's: the heading x1(k) + v(k) [deg]), an array of its p outputs in order for
        p > 1 (docs/protocol.md §6.1); :attr:`outputs` is z as p numbers either way.
    u_applied : the control u(k-1) the plant applied over [k-1, k) (0 at k = 0).
    psi_cmd : heading command ψ_cmd(k) in force at tick k [deg].
    """

    run: RunId
    epoch: Epoch
    k: Tick
    t: Finite
    z: Finite | OutputVector
    u_applied: Finite
    psi_cmd: Finite

    @property
    def outputs(self) -> tuple[float, ...]:
        """z(k) as its p outputs: ``(z,)`` for one output."""
        z = self.z
        return (z,) if type(z) is float else z  # type: ignore[return-value]

    def _check(self) -> None:
        if self.run not in _RUN_OK:
            _RUNS.check("Measurement.run", self.run)


class Truth(WireMessage, frozen=True, gc=False):
    """``plant/truth``: telemetry of the simulated vehicle's true state (never used by control).

    Attributes
    ----------
    run, epoch, k, t : as in :class:`Measurement`.
    x : true state x(k), the model's n states in its order (the paper's: heading deg, rate
        deg/s, angular acceleration deg/s²).
    theta : the true parameters in force at tick k, name -> value (the paper's: J, C).
    """

    run: RunId
    epoch: Epoch
    k: Tick
    t: Finite
    x: StateVector
    theta: Theta

    def _check(self) -> None:
        if not (self.run in _RUN_OK and _PARAMS.known.issuperset(self.theta)):
            _RUNS.check("Truth.run", self.run)
            _PARAMS.check_keys("Truth.theta", self.theta)


class WorkerReport(WireMessage, frozen=True, gc=False):
    """``worker/<wid>/report``: one hypothesis filter's result for tick k.

    Attributes
    ----------
    run, epoch, k : as in :class:`Measurement`; ``epoch`` that of the measurement filtered.
    wid : the worker (hypothesis) id; equals the ``<wid>`` of the key.
    theta : the hypothesis θ_i, parameter name -> value (e.g. ``{"J": 2560.0, "C": 150.0}``).
    loglik : ℓ_i(k) = -½ (ln(2π S) + ν²/S), the log-likelihood of z(k) under θ_i.
    u : the hypothesis's control u_i(k).
    x : filtered state x̂_i(k|k), n entries.
    P : filtered covariance P_i(k|k), n × n as n rows of n floats (row-major, nested).
    """

    run: RunId
    epoch: Epoch
    k: Tick
    wid: Id
    theta: Theta
    loglik: Finite
    u: Finite
    x: StateVector
    P: Covariance

    def _check(self) -> None:
        n = "WorkerReport"
        if not (self.run in _RUN_OK and self.wid in _ID_OK
                and _PARAMS.known.issuperset(self.theta)):
            _RUNS.check(f"{n}.run", self.run)
            _IDS.check(f"{n}.wid", self.wid)
            _PARAMS.check_keys(f"{n}.theta", self.theta)
        _check_covariance(f"{n}.P", self.P, len(self.x))


MAX_BATCH: Final = 64
"""Most reports in one :class:`WorkerReports` (a worker process of more hypotheses sends
several)."""


class WorkerReports(WireMessage, frozen=True, gc=False):
    """``worker/<id>/reports``: the reports of the hypotheses one worker process hosts, one
    message a tick instead of one each (docs/protocol.md §6.3.1). Each entry is the
    :class:`WorkerReport` its hypothesis would publish alone, the same map and rules, so a
    receiver checks each on its own.

    Attributes
    ----------
    id : the publishing process's id, its first hypothesis's wid; equals the ``<id>`` of the
        key.
    reports : the reports, 1 to :data:`MAX_BATCH`, of distinct wids.
    """

    id: Id
    reports: Annotated[tuple[WorkerReport, ...], Meta(min_length=1, max_length=MAX_BATCH)]

    def _check(self) -> None:
        if self.id not in _ID_OK:
            _IDS.check("WorkerReports.id", self.id)
        _check_distinct("WorkerReports.reports", tuple(r.wid for r in self.reports))


def batch_capacity(n: int, parameters: int) -> int:
    """The most reports of a model of n states and a θ of ``parameters`` names that one
    :class:`WorkerReports` carries within the limit of values of docs/protocol.md §4.2 (an
    entry: its slot in the array, its map of 10, θ, and x and P's n + n + n² values)."""
    per_entry = 11 + parameters + 2 * n + n * n
    return max(1, min(MAX_BATCH, (MAX_VALUES - 3) // per_entry))


class FusionControl(WireMessage, frozen=True, omit_defaults=True, gc=False):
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

    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    u: Finite
    posterior: Posterior
    x: StateVector
    alive: Ids
    missing: Ids
    fallback: bool
    rejected: Count
    implausible: Counts = field(default_factory=dict)
    quarantined: Ids = ()
    readopted: Count = 0

    def _check(self) -> None:
        n = "FusionControl"
        if not (self.run in _RUN_OK and self.fid in _ID_OK
                and _ID_OK.issuperset(self.posterior) and _ID_OK.issuperset(self.alive)
                and _ID_OK.issuperset(self.missing) and _ID_OK.issuperset(self.implausible)
                and _ID_OK.issuperset(self.quarantined)):
            _RUNS.check(f"{n}.run", self.run)
            _IDS.check(f"{n}.fid", self.fid)
            _IDS.check_keys(f"{n}.posterior", self.posterior)
            _IDS.check_all(f"{n}.alive", self.alive)
            _IDS.check_all(f"{n}.missing", self.missing)
            _IDS.check_keys(f"{n}.implausible", self.implausible)
            _IDS.check_all(f"{n}.quarantined", self.quarantined)
        _check_posterior(f"{n}.posterior", self.posterior)
        _check_distinct(f"{n}.alive", self.alive)
        _check_distinct(f"{n}.missing", self.missing)
        if not set(self.alive).isdisjoint(self.missing):
            raise _fail(f"{n}.missing", "expected ids disjoint from alive",
                        sorted(set(self.alive) & set(self.missing)), RejectReason.RANGE)
        _check_distinct(f"{n}.quarantined", self.quarantined)


class BankSlot(Struct, frozen=True, gc=False):
    """A running hypothesis of a moving bank: its id and θ, parameter name -> value, every
    value > 0 (the paper's: ``{"J": 2560.0, "C": 150.0}``; docs/protocol.md §6.9)."""

    id: Id
    theta: PositiveTheta


Slots = Annotated[tuple[BankSlot, ...], Meta(min_length=1, max_length=MAX_ENTRIES)]
#: FusionState.chains: wid -> a worker's x̂_i(k|k)
ChainEstimates = Annotated[dict[Id, StateVector], Meta(max_length=MAX_ENTRIES)]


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


class FusionState(WireMessage, frozen=True, omit_defaults=True, gc=False):
    """Reply of the ``fusion/<fid>/state`` queryable: the latest fused state, for a hand-off.

    Attributes
    ----------
    run : run id.
    epoch : the epoch of the tick fused.
    k : the tick of the latest fused state.
    fid : the replying replica.
    x : fused x̂(k|k).
    P : fused P(k|k) = Σ p_i (P_i + (x̂_i - x̂)(x̂_i - x̂)ᵀ), nested n × n.
    posterior : p_i(k), wid -> p.
    bank : (a moving bank only) the bank for tick k + 1 and the rule's memory, so that a
        replica adopting this state continues the same bank (None: a fixed bank).
    chains : wid -> x̂_i(k|k) of the reports of tick k this replica verified (the workers'
        chains, docs/protocol.md §8.1), so that a replica adopting this state checks their
        next reports exactly (None: omitted, e.g. a state too large with them).
    """

    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    x: StateVector
    P: Covariance
    posterior: Posterior
    bank: BankSnapshot | None = None
    chains: ChainEstimates | None = None

    def _check(self) -> None:
        n = "FusionState"
        if not (self.run in _RUN_OK and self.fid in _ID_OK
                and _ID_OK.issuperset(self.posterior)):
            _RUNS.check(f"{n}.run", self.run)
            _IDS.check(f"{n}.fid", self.fid)
            _IDS.check_keys(f"{n}.posterior", self.posterior)
        _check_covariance(f"{n}.P", self.P, len(self.x))
        _check_posterior(f"{n}.posterior", self.posterior)
        if self.bank is not None:
            _check_slots(f"{n}.bank", self.bank.slots, self.bank.leader)
        if self.chains is not None:
            if not _ID_OK.issuperset(self.chains):
                _IDS.check_keys(f"{n}.chains", self.chains)
            for wid, x in self.chains.items():
                if len(x) != len(self.x):
                    raise _fail(f"{n}.chains[{wid!r}]", f"expected {len(self.x)} entries "
                                "(as x)", x, RejectReason.RANGE)


class Bank(WireMessage, frozen=True, omit_defaults=True, gc=False):
    """``fusion/<fid>/bank``: a replica's moving bank, from tick ``k`` on (docs/protocol.md §6.9).

    Attributes
    ----------
    run : run id.
    epoch : the epoch of the tick the replica fused last.
    k : the first tick this bank applies to.
    fid : the publishing replica; equals the ``<fid>`` of the key.
    slots : the running hypotheses (:class:`BankSlot`: id, θ by name) in slot order.
    leader, streak, added : the rule's memory (:class:`pac.core.moving.BankState`).
    move : the last move, decided at tick ``move.k`` = k − 1 (None: the bank at the start).
    """

    run: RunId
    epoch: Epoch
    k: Tick
    fid: Id
    slots: Slots
    leader: Leader
    streak: Count
    added: Count
    move: BankMove | None = None

    def _check(self) -> None:
        n = "Bank"
        if not (self.run in _RUN_OK and self.fid in _ID_OK):
            _RUNS.check(f"{n}.run", self.run)
            _IDS.check(f"{n}.fid", self.fid)
        _check_slots(n, self.slots, self.leader)
        mv = self.move
        if mv is not None:
            for what in ("added", "retired"):
                slot = getattr(mv, what)
                _IDS.check(f"{n}.move.{what}.id", slot.id)
                _PARAMS.check_keys(f"{n}.move.{what}.theta", slot.theta)
            if mv.index >= len(self.slots):
                raise _fail(f"{n}.move.index", f"expected a slot index < {len(self.slots)}",
                            mv.index, RejectReason.RANGE)
            if mv.k >= self.k:
                raise _fail(f"{n}.move.k", f"expected a tick before k = {self.k}", mv.k,
                            RejectReason.RANGE)


def bank_snapshot(state: moving.BankState, parameters: Sequence[str]) -> BankSnapshot:
    """The wire form of a :class:`pac.core.moving.BankState` whose θ are the model's
    ``parameters`` in order."""
    return BankSnapshot(slots=tuple(bank_slot(s, parameters) for s in state.slots),
                        leader=state.leader, streak=state.streak, added=state.added)


def bank_state(snapshot: BankSnapshot, parameters: Sequence[str]) -> moving.BankState:
    """The :class:`pac.core.moving.BankState` of a wire snapshot, θ in the order of the
    model's ``parameters`` (a received snapshot names them all: :mod:`pac.wire.bounds`)."""
    return moving.BankState(tuple(core_slot(s, parameters) for s in snapshot.slots),
                            snapshot.leader, snapshot.streak, snapshot.added)


def core_move(move: BankMove, parameters: Sequence[str]) -> moving.Move:
    """The :class:`pac.core.moving.Move` of a wire move (θ as in :func:`bank_state`)."""
    return moving.Move(k=move.k, index=move.index, kind=move.kind,
                       added=core_slot(move.added, parameters),
                       retired=core_slot(move.retired, parameters))


def core_slot(slot: BankSlot, parameters: Sequence[str]) -> moving.Slot:
    """The :class:`pac.core.moving.Slot` of a wire slot, θ in the order of ``parameters``."""
    return moving.Slot(slot.id, theta=[slot.theta[p] for p in parameters])


def bank_slot(slot: moving.Slot, parameters: Sequence[str]) -> BankSlot:
    """The wire form of a :class:`pac.core.moving.Slot`, θ named by the model's
    ``parameters``."""
    return BankSlot(id=slot.id,
                    theta={p: float(v) for p, v in zip(parameters, slot.theta, strict=True)})


def bank_move(move: moving.Move, parameters: Sequence[str]) -> BankMove:
    """The wire form of a :class:`pac.core.moving.Move`."""
    return BankMove(k=move.k, kind=move.kind, index=move.index,
                    added=bank_slot(move.added, parameters),
                    retired=bank_slot(move.retired, parameters))


class HeadingCommand(WireMessage, frozen=True, omit_defaults=True, gc=False):
    """``cmd/heading``: an operator's heading command.

    Attributes
    ----------
    psi_cmd : commanded heading [deg].
    run : optional; if present, must match the receiver's run.
    t : optional time stamp of the command [s] (informational).
    k : optional tick from which the command applies; the plant applies it from the next tick
        if absent.
    """

    psi_cmd: Finite
    run: RunId | None = None
    t: Finite | None = None
    k: Tick | None = None

    def _check(self) -> None:
        if self.run is not None and self.run not in _RUN_OK:
            _RUNS.check("HeadingCommand.run", self.run)


class Probe(WireMessage, frozen=True, omit_defaults=True, gc=False):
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

    run: RunId
    epoch: Epoch
    n: Tick
    unheard: Ids = ()

    def _check(self) -> None:
        if not (self.run in _RUN_OK and _ID_OK.issuperset(self.unheard)):
            _RUNS.check("Probe.run", self.run)
            _IDS.check_all("Probe.unheard", self.unheard)
        _check_distinct("Probe.unheard", self.unheard)


class Ready(WireMessage, frozen=True, omit_defaults=True, gc=False):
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

    run: RunId
    epoch: Epoch
    n: Tick
    role: Literal["worker", "fusion"]
    id: Id
    heard: Ids
    wid: Id | None = None

    def _check(self) -> None:
        if not (self.run in _RUN_OK and self.id in _ID_OK and _ID_OK.issuperset(self.heard)):
            _RUNS.check("Ready.run", self.run)
            _IDS.check("Ready.id", self.id)
            _IDS.check_all("Ready.heard", self.heard)
        if self.wid is not None and self.wid not in _ID_OK:
            _IDS.check("Ready.wid", self.wid)
        _check_distinct("Ready.heard", self.heard)


Message = (Measurement | Truth | WorkerReport | WorkerReports | FusionControl | FusionState
           | HeadingCommand | Probe | Ready | Bank)
M = TypeVar("M", Measurement, Truth, WorkerReport, WorkerReports, FusionControl, FusionState,
            HeadingCommand, Probe, Ready, Bank)


# ---------------------------------------------------------------------------------------------
# the rules shared by several messages

def _check_covariance(path: str, P: Any, n: int) -> None:
    """n × n (n the length of the state vector beside it), symmetric within tolerance,
    diagonal >= -tolerance (the entries are finite)."""
    if n == 3 and len(P) == 3 and len(P[0]) == 3 and len(P[1]) == 3 and len(P[2]) == 3:
        (a, b, c), (d, e, f), (g, h, i) = P
        if b == d and c == g and f == h and a >= 0.0 and e >= 0.0 and i >= 0.0:
            return  # exactly symmetric, as every sender that symmetrizes P sends it
    if len(P) != n:
        raise _fail(path, f"expected {n} rows (the state vector's length)", P,
                    RejectReason.RANGE)
    for r, row in enumerate(P):
        if len(row) != n:
            raise _fail(f"{path}[{r}]", f"expected {n} entries (the state vector's length)",
                        row, RejectReason.RANGE)
    tol = 1e-12 + SYMMETRY_RTOL * max(abs(v) for row in P for v in row)
    for r in range(n):
        if P[r][r] < -tol:
            raise _fail(f"{path}[{r}][{r}]", "expected variance >= 0", P[r][r],
                        RejectReason.RANGE)
        for s in range(r + 1, n):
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


def _check_slots(path: str, slots: tuple[BankSlot, ...], leader: int) -> None:
    """Slot ids of id syntax and distinct, θ's names of parameter syntax; the leader one of
    the slots (or -1)."""
    ids = tuple(slot.id for slot in slots)
    if not _ID_OK.issuperset(ids):
        for i, wid in enumerate(ids):
            _IDS.check(f"{path}.slots[{i}].id", wid)
    for i, slot in enumerate(slots):
        if not _PARAMS.known.issuperset(slot.theta):
            _PARAMS.check_keys(f"{path}.slots[{i}].theta", slot.theta)
    _check_distinct(f"{path}.slots", ids)
    if leader >= len(slots):
        raise _fail(f"{path}.leader", f"expected a slot index < {len(slots)} or -1", leader,
                    RejectReason.RANGE)
