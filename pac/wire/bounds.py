"""Ranges (docs/protocol.md §4.5): :class:`Bounds`, the limits of the physical fields a
service accepts, derived from its scenario, and :func:`check_bounds`, which refuses a message
with a field outside them (reason ``range``).

Finite is not enough: one ``1e308`` overflows whoever multiplies it. Observers check types only
and pass no bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pac.core import bank, kalman
from pac.wire.messages import (
    Bank,
    BankSlot,
    FusionControl,
    FusionState,
    HeadingCommand,
    Measurement,
    Message,
    Truth,
    WorkerReport,
)
from pac.wire.rejects import RejectReason, _fail

if TYPE_CHECKING:
    from pac.core.scenario import Scenario


@dataclass(frozen=True)
class Bounds:
    """Ranges of the physical fields a service accepts (docs/protocol.md, "Ranges").

    Finiteness alone lets ``1e308`` through, and one such value overflows the arithmetic of
    whoever receives it. Every bound is far outside what a working loop produces and small
    enough that no sum or square a service forms from accepted values can overflow.

    Attributes
    ----------
    heading : |ψ_cmd| ≤ heading [deg]: the scenario's command limit (default 180°).
    state : |x_j| (heading, rate, acceleration) and |z_j| ≤ state: 100 × the command limit.
    control : |u| ≤ control [V] of the controls asked for (u_i, the fused u: unsaturated, 1e6).
    applied : |u_applied| ≤ applied [V]: the scenario's actuator limit ``u_max``, else 1e6.
    covariance : |P_ij| ≤ covariance: (2 · state)², the spread of two estimates in range.
    loglik_max : ℓ ≤ −½·ln det(2πR): the innovation covariance S = H P⁻ Hᵀ + R is at least
        R (eq. 7, 9; −½·ln(2πR) for one output).
    loglik_min : ℓ ≥ loglik_min: below any innovation in range (ν ≤ 2 · state, S ≥ R).
    parameters : the names of θ's parameters a moving bank's slots carry, exactly (Bank,
        FusionState.bank; None: any names, as the message's own rules allow).
    theta_lower, theta_upper : each parameter's limits, the scenario's ``[bank]`` ones
        (:attr:`pac.core.moving.BankRule.lower`, ``upper``; empty: none).
    n : the model's state size: every state vector has n entries and every covariance
        n × n (None: any size, as the message's own rules allow).
    p : the model's number of outputs: a Measurement's z is a number for p = 1, an array of
        p entries for p > 1 (None: either).
    """

    heading: float = 180.0
    state: float = 18_000.0
    control: float = 1e6
    applied: float = 1e6
    covariance: float = 4 * 18_000.0**2
    loglik_max: float = math.inf
    loglik_min: float = -1e15
    parameters: tuple[str, ...] | None = None
    theta_lower: tuple[float, ...] = ()
    theta_upper: tuple[float, ...] = ()
    n: int | None = None
    p: int | None = None

    @classmethod
    def for_scenario(cls, sc: Scenario) -> Bounds:
        """The bounds of a scenario's loop."""
        heading = sc.command_limit
        state = 100.0 * heading
        return cls(heading=heading, state=state,
                   applied=1e6 if sc.u_max is None else sc.u_max,
                   covariance=(2.0 * state) ** 2,
                   loglik_max=float(kalman.loglik_offset(bank.measurement_covariance(sc))),
                   parameters=sc.model.parameters, theta_lower=sc.bank.lower,
                   theta_upper=sc.bank.upper, n=sc.model.n, p=sc.model.p)


def _within(path: str, value: float, bound: float, what: str) -> None:
    if not abs(value) <= bound:
        raise _fail(path, f"expected |{what}| <= {bound:g}", value, RejectReason.RANGE)


def _within_vec(path: str, values: tuple[float, ...], bound: float, what: str) -> None:
    if not max(map(abs, values)) <= bound:  # fast path
        for i, value in enumerate(values):
            _within(f"{path}[{i}]", value, bound, what)


def _states(path: str, x: tuple[float, ...], b: Bounds) -> None:
    """``x`` has the model's n entries (a covariance's rows follow x: the message's rule)."""
    if b.n is not None and len(x) != b.n:
        raise _fail(path, f"expected {b.n} entries (the model's states)", x,
                    RejectReason.RANGE)


def check_bounds(msg: Message, b: Bounds) -> None:
    """Raise :class:`WireError` (reason ``range``) if a field of ``msg`` is outside ``b``."""
    if isinstance(msg, WorkerReport):  # the services' hot paths: comparisons only, no calls
        x, P = msg.x, msg.P
        s, c = b.state, b.covariance
        if len(x) == 3 and b.n in (None, 3):
            (p0, p1, p2), (p3, p4, p5), (p6, p7, p8) = P
            x0, x1, x2 = x
            ok = (b.loglik_min <= msg.loglik <= b.loglik_max
                  and -b.control <= msg.u <= b.control
                  and -s <= x0 <= s and -s <= x1 <= s and -s <= x2 <= s
                  and -c <= p0 <= c and -c <= p1 <= c and -c <= p2 <= c and -c <= p3 <= c
                  and -c <= p4 <= c and -c <= p5 <= c and -c <= p6 <= c and -c <= p7 <= c
                  and -c <= p8 <= c)
        else:
            ok = (b.n in (None, len(x)) and b.loglik_min <= msg.loglik <= b.loglik_max
                  and -b.control <= msg.u <= b.control
                  and all(-s <= v <= s for v in x)
                  and all(-c <= v <= c for row in P for v in row))
    elif isinstance(msg, Measurement):
        z, s = msg.z, b.state
        ok = (msg.t >= 0.0
              and (-s <= z <= s and b.p in (None, 1) if isinstance(z, float)
                   else b.p in (None, len(z)) and all(-s <= v <= s for v in z))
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
                        f"{b.loglik_max:.6g}] (the Gaussian bound -ln det(2 pi R)/2)", msg.loglik,
                        RejectReason.RANGE)
        _within(f"{n}.u", msg.u, b.control, "u")
        _states(f"{n}.x", msg.x, b)
        _within_vec(f"{n}.x", msg.x, b.state, "x")
        for i, row in enumerate(msg.P):
            _within_vec(f"{n}.P[{i}]", row, b.covariance, "P")
    elif isinstance(msg, Measurement):
        n = "Measurement"
        if msg.t < 0.0:
            raise _fail(f"{n}.t", "expected t >= 0", msg.t, RejectReason.RANGE)
        if isinstance(msg.z, float):
            if b.p not in (None, 1):
                raise _fail(f"{n}.z", f"expected an array of {b.p} entries (the model's "
                            "outputs)", msg.z, RejectReason.RANGE)
            _within(f"{n}.z", msg.z, b.state, "z")
        else:
            if b.p is not None and len(msg.z) != b.p:
                raise _fail(f"{n}.z", "expected a number (the model's one output)" if b.p == 1
                            else f"expected {b.p} entries (the model's outputs)", msg.z,
                            RejectReason.RANGE)
            _within_vec(f"{n}.z", msg.z, b.state, "z")
        _within(f"{n}.u_applied", msg.u_applied, b.applied, "u_applied")
        _within(f"{n}.psi_cmd", msg.psi_cmd, b.heading, "psi_cmd")
    elif isinstance(msg, FusionControl):
        _within("FusionControl.u", msg.u, b.control, "u")
        _states("FusionControl.x", msg.x, b)
        _within_vec("FusionControl.x", msg.x, b.state, "x")
    elif isinstance(msg, Truth):
        _states("Truth.x", msg.x, b)
        _within_vec("Truth.x", msg.x, b.state, "x")
    elif isinstance(msg, FusionState):
        _states("FusionState.x", msg.x, b)
        _within_vec("FusionState.x", msg.x, b.state, "x")
        for i, row in enumerate(msg.P):
            _within_vec(f"FusionState.P[{i}]", row, b.covariance, "P")
        for wid, x in (msg.chains or {}).items():
            _within_vec(f"FusionState.chains[{wid!r}]", x, b.state, "x")
    elif isinstance(msg, HeadingCommand):
        _within("HeadingCommand.psi_cmd", msg.psi_cmd, b.heading, "psi_cmd")
    if isinstance(msg, Bank):
        _within_theta("Bank.slots", msg.slots, b)
        if msg.move is not None:
            _within_theta("Bank.move.added", (msg.move.added,), b, indexed=False)
            _within_theta("Bank.move.retired", (msg.move.retired,), b, indexed=False)
    elif isinstance(msg, FusionState) and msg.bank is not None:
        _within_theta("FusionState.bank.slots", msg.bank.slots, b)


def _within_theta(path: str, slots: tuple[BankSlot, ...], b: Bounds, *,
                  indexed: bool = True) -> None:
    """Each slot's θ names the model's parameters, each within the bank's limits (relative
    slack 1e-9: a step that lands on a limit)."""
    if b.parameters is None:
        return
    names = b.parameters
    limits = tuple(zip(names, b.theta_lower, b.theta_upper, strict=True)) if b.theta_lower \
        else tuple((p, 0.0, math.inf) for p in names)
    for i, s in enumerate(slots):
        where = f"{path}[{i}]" if indexed else path
        if len(s.theta) != len(names) or not all(p in s.theta for p in names):
            raise _fail(f"{where}.theta", f"expected the model's parameters {list(names)}",
                        sorted(s.theta), RejectReason.RANGE)
        for what, lo, hi in limits:
            value = s.theta[what]
            if not lo * (1 - 1e-9) <= value <= hi * (1 + 1e-9):
                raise _fail(f"{where}.theta.{what}", f"expected {what} in [{lo:g}, {hi:g}] "
                            f"(the scenario's bank limits)", value, RejectReason.RANGE)
