"""A model family as data plus one function (docs/models.md).

A user's factory ``f(theta, plant) -> LinearModel`` maps a hypothesis's parameters ``theta``
(name -> value) and the scenario's ``[plant]`` table to a continuous-time linear-Gaussian model

    dx = (A x + B u) dt + G dw,   y = H x + v,

which pac discretizes by exact zero-order hold (:func:`pac.core.model.discretize_zoh`) and runs as
one Kalman filter and LQ controller per hypothesis. The scenario names its factory in
``[model] factory``: a built-in (:data:`BUILTIN_FACTORIES`), ``file.py:function`` (a path
relative to the scenario file) or ``package.module:function``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pac.core import Array, checks


class ModelError(ValueError):
    """A model or its factory is malformed; the message names the field and the value."""


def _matrix(value: ArrayLike, name: str) -> Array:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"LinearModel.{name} = {value!r}: not a matrix of numbers ({exc})"
                         ) from None
    if a.ndim != 2 or 0 in a.shape:
        raise ModelError(f"LinearModel.{name} has shape {a.shape}: must be a 2-D matrix")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"LinearModel.{name} = {a.tolist()!r}: must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LinearModel:
    """A continuous-time linear-Gaussian model of one hypothesis: ``A (n, n)``, ``B (n, 1)``
    (one control), ``G (n, q)`` (the channels of the plant noise w), ``H (p, n)`` (the p
    measured outputs, y = H x + v), the states' names and units, ``reference``: the
    state the command sets (x_ref is the command there and 0 elsewhere), and
    ``control_unit``: the unit of the control u (the paper's V; "" when not given), which
    names u's field on the live channels (docs/foxglove.md)."""

    A: Array
    B: Array
    G: Array
    H: Array
    states: tuple[str, ...]
    units: tuple[str, ...] = field(default=())
    reference: str = ""
    control_unit: str = ""

    def __init__(self, A: ArrayLike, B: ArrayLike, G: ArrayLike, H: ArrayLike,
                 states: Sequence[str], units: Sequence[str] = (), reference: str = "",
                 control_unit: str = "") -> None:
        set_ = object.__setattr__
        set_(self, "A", _matrix(A, "A"))
        set_(self, "B", _matrix(B, "B"))
        set_(self, "G", _matrix(G, "G"))
        set_(self, "H", _matrix(H, "H"))
        n = self.A.shape[0]
        if self.A.shape != (n, n):
            raise ModelError(f"LinearModel.A has shape {self.A.shape}: must be square (n, n)")
        if self.B.shape != (n, 1):
            raise ModelError(f"LinearModel.B has shape {self.B.shape}: must be ({n}, 1) "
                             "(one control)")
        if self.G.shape[0] != n:
            raise ModelError(f"LinearModel.G has shape {self.G.shape}: must be ({n}, q)")
        if self.H.shape[1] != n:
            raise ModelError(f"LinearModel.H has shape {self.H.shape}: must be (p, {n})")
        names = tuple(states)
        if len(names) != n or not all(isinstance(s, str) and s for s in names):
            raise ModelError(f"LinearModel.states = {states!r}: must name the {n} states")
        if len(set(names)) != n:
            raise ModelError(f"LinearModel.states = {states!r}: names must be distinct")
        unit_names = tuple(units) if units else ("",) * n
        if len(unit_names) != n or not all(isinstance(u, str) for u in unit_names):
            raise ModelError(f"LinearModel.units = {units!r}: must give {n} units")
        ref = reference or names[0]
        if ref not in names:
            raise ModelError(f"LinearModel.reference = {reference!r}: not one of {names}")
        if not isinstance(control_unit, str):
            raise ModelError(f"LinearModel.control_unit = {control_unit!r}: must be a string")
        set_(self, "states", names)
        set_(self, "units", unit_names)
        set_(self, "reference", ref)
        set_(self, "control_unit", control_unit)

    @property
    def n(self) -> int:
        """The state size."""
        return int(self.A.shape[0])

    @property
    def reference_index(self) -> int:
        return self.states.index(self.reference)

    @classmethod
    def from_statespace(cls, sys: Any, G: ArrayLike | None = None, *,
                        states: Sequence[str] | None = None, units: Sequence[str] = (),
                        reference: str = "", control_unit: str = "") -> LinearModel:
        """The model of a continuous python-control ``StateSpace`` (its attributes ``A``,
        ``B``, ``C``, ``D`` and ``dt``): H = C, the plant noise entering through ``G``
        (default B: noise on the control channel). ``D`` must be zero (the measurement does
        not see u) and ``dt`` 0 (continuous time)."""
        dt = getattr(sys, "dt", 0)
        if dt not in (0, None):
            raise ModelError(f"from_statespace: sys.dt = {dt!r}: give a continuous-time "
                             "system (dt = 0); pac discretizes it itself")
        D = np.asarray(sys.D, dtype=float)
        if np.any(D != 0.0):
            raise ModelError(f"from_statespace: sys.D = {D.tolist()!r}: must be zero")
        A = np.asarray(sys.A, dtype=float)
        names = tuple(states) if states is not None else tuple(
            f"x{i}" for i in range(A.shape[0]))
        return cls(A=A, B=sys.B, G=sys.B if G is None else G, H=sys.C, states=names,
                   units=units, reference=reference, control_unit=control_unit)


#: A factory: (theta by name, the scenario's [plant] table) -> the hypothesis's model.
Factory = Callable[[Mapping[str, float], Mapping[str, Any]], LinearModel]
#: A nonlinear truth: dxdt(x (..., n), u (...), theta by name, plant) -> (..., n).
Derivative = Callable[[Array, Array, Mapping[str, float], Mapping[str, Any]], Array]

#: The built-in factories and truths by name (:mod:`pac.core.vehicles`), resolved on use.
BUILTIN_FACTORIES = {
    "auv-heading": "pac.core.vehicles:auv_heading",
    "remus-pitch": "pac.core.vehicles:remus_pitch",
}
BUILTIN_TRUTHS = {
    "auv-heading-nonlinear": "pac.core.vehicles:auv_heading_nonlinear",
}


def resolve(spec: str, field_name: str, base: Path | None,
            builtins: Mapping[str, str] = BUILTIN_FACTORIES) -> Callable[..., Any]:
    """The function ``spec`` names: a built-in name, ``file.py:function`` (relative to
    ``base``, the scenario file's folder) or ``package.module:function``. Raises ModelError
    naming ``field_name`` and ``spec``."""
    spec = builtins.get(spec, spec)
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ModelError(f"'{field_name}' = {spec!r}: must be a built-in "
                         f"({', '.join(builtins)}), 'file.py:function' or "
                         "'package.module:function'")
    if module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise ModelError(f"'{field_name}' = {spec!r}: no file {str(path)!r}")
        mod_id = f"pac_user_model_{abs(hash(str(path.resolve())))}"
        loader = importlib.util.spec_from_file_location(mod_id, path)
        if loader is None or loader.loader is None:
            raise ModelError(f"'{field_name}' = {spec!r}: cannot load {str(path)!r}")
        module = importlib.util.module_from_spec(loader)
        sys.modules[mod_id] = module
        try:
            loader.loader.exec_module(module)
        except Exception as exc:
            del sys.modules[mod_id]
            raise ModelError(f"'{field_name}' = {spec!r}: importing {str(path)!r} raised "
                             f"{type(exc).__name__}: {exc}") from exc
    else:
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:
            raise ModelError(f"'{field_name}' = {spec!r}: cannot import {module_name!r}: "
                             f"{type(exc).__name__}: {exc}") from exc
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ModelError(f"'{field_name}' = {spec!r}: {module_name!r} has no function "
                         f"{attr!r}")
    return fn


def call_factory(factory: Factory, spec: str, theta: Mapping[str, float],
                 plant: Mapping[str, Any], where: str) -> LinearModel:
    """``factory(theta, plant)``, its failures as ModelError naming ``where`` (the hypothesis
    or truth segment), ``theta`` and the factory ``spec``."""
    try:
        out = factory(dict(theta), dict(plant))
    except ModelError as exc:
        raise ModelError(f"{where} {dict(theta)}: model.factory {spec!r}: {exc}") from None
    except Exception as exc:
        raise ModelError(f"{where} {dict(theta)}: model.factory {spec!r} raised "
                         f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(out, LinearModel):
        raise ModelError(f"{where} {dict(theta)}: model.factory {spec!r} returned "
                         f"{type(out).__name__}, not a pac.LinearModel")
    return out


def controllable(Phi: Array, Gam: Array) -> bool:
    """Whether (Φ, Γ) is controllable: rank [Γ, ΦΓ, …, Φⁿ⁻¹Γ] = n."""
    n = Phi.shape[0]
    cols = [Gam.reshape(n, -1)]
    for _ in range(n - 1):
        cols.append(Phi @ cols[-1])
    return bool(np.linalg.matrix_rank(np.hstack(cols)) == n)


def observable(Phi: Array, H: Array) -> bool:
    """Whether (Φ, H) is observable: rank [H; HΦ; …; HΦⁿ⁻¹] = n."""
    return controllable(Phi.T, H.reshape(-1, Phi.shape[0]).T)


def rk4(dxdt: Callable[[Array, Array], Array], x: Array, u: Array, dt: float,
        substeps: int) -> Array:
    """x after ``dt`` of ẋ = dxdt(x, u) with u held: ``substeps`` classical Runge–Kutta steps
    of dt / substeps, vectorized over the leading axes of ``x (..., n)`` and ``u (...)``."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = dxdt(x, u)
        k2 = dxdt(x + 0.5 * h * k1, u)
        k3 = dxdt(x + 0.5 * h * k2, u)
        k4 = dxdt(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def check_parameters(theta: Mapping[str, Any], names: Sequence[str], where: str
                     ) -> dict[str, float]:
    """``theta`` with every one of ``names`` as a finite number; FieldError naming
    ``where.name`` for a missing or bad one, or an unknown key."""
    unknown = sorted(set(theta) - set(names))
    if unknown:
        raise checks.FieldError(f"unknown key '{where}.{unknown[0]}': not a parameter of "
                                f"[model] parameters ({', '.join(names)})",
                                f"{where}.{unknown[0]}")
    return {p: checks.number(checks.required(theta, p, where), f"{where}.{p}") for p in names}
