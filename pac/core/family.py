"""A scenario of any model family (docs/models.md): the ``[model]``, ``[plant]``, ``[[truth]]``
and ``[hypotheses]`` tables of a model other than the paper's, the models every hypothesis
gets from its factory, and the checks made at load: shapes, a structure (states, G, H) shared
by every hypothesis, controllability and observability of each discretized hypothesis.

The paper's scenarios do not come here (:func:`pac.core.scenario.from_dict` reads them);
:func:`models` serves both.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path, PurePosixPath
from typing import Any, Final

import numpy as np

from pac.core import Array, checks, linear_model, model
from pac.core.linear_model import LinearModel, ModelError
from pac.core.moving import BankRule
from pac.core.scenario import (
    _TABLES,
    DEFAULT_SUBSTEPS,
    Q_MAX,
    R_MAX,
    R_MIN,
    Hypothesis,
    ModelFamily,
    Scenario,
    ScenarioError,
    Segment,
    _checked,
    _command,
    _covariance,
    _get,
    _hypothesis_ids,
    _matrix,
    _name_and_ticks,
    _numbers,
    _posterior,
    _psd,
    _truth,
    _value,
    bank_rule_fields,
)

#: Keys of another model's [bank] table: the rule's shared fields, and per parameter of θ its
#: geometric ``step`` and its limits ``min`` and ``max`` (tables name -> value).
_BANK_KEYS: Final = {"moving", "threshold", "dwell", "refine", "refine_min_step", "step",
                     "min", "max"}
#: A moving bank's limits default to this factor either side of the nominal θ (the paper's).
_LIMIT_FACTOR: Final = 10


def bank_rule(t: dict[str, Any], dt: float, fam: ModelFamily,
              hypotheses: tuple[Hypothesis, ...], floor: float) -> BankRule:
    """Another model's ``[bank]`` (docs/models.md, "A bank that moves"): the shared fields
    (:func:`pac.core.scenario.bank_rule_fields`) and, per parameter, ``step`` (> 1, default
    1.5), ``min`` and ``max`` (default: the nominal value / 10 and · 10, or the bank's
    extremes beyond them). A moving bank steps θ geometrically: every hypothesis's θ must be
    positive."""
    shared = bank_rule_fields(t, dt, len(hypotheses), floor)
    names = fam.parameters
    values = np.array([h.theta for h in hypotheses], dtype=float)  # (H, P)

    def per_parameter(key: str, default: list[float]) -> tuple[float, ...]:
        raw = t.get(key, {})
        if not isinstance(raw, dict):
            raise checks.invalid(f"bank.{key}", raw,
                                 f"must be a table parameter = value: {{ {names[0]} = ... }}")
        for p in raw:
            if p not in names:
                raise checks.invalid(f"bank.{key}.{p}", raw[p],
                                     f"not a parameter of the model ({', '.join(names)})")
        out = []
        for p, d in zip(names, default, strict=True):
            v = raw.get(p, d)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise checks.invalid(f"bank.{key}.{p}", v, "must be a finite number")
            out.append(float(v))
        return tuple(out)

    if shared["moving"] and np.any(values <= 0.0):
        i, j = np.argwhere(values <= 0.0)[0]
        raise checks.invalid("bank.moving", True,
                             f"steps θ geometrically: hypothesis {hypotheses[i].id!r} has "
                             f"{names[j]} = {float(values[i, j])!r} (must be > 0)")
    steps = per_parameter("step", [BankRule.step_J] * len(names))
    lower = per_parameter("min", [min(v / _LIMIT_FACTOR, float(lo)) for v, lo in
                                  zip(fam.nominal, values.min(axis=0), strict=True)])
    upper = per_parameter("max", [max(v * _LIMIT_FACTOR, float(hi)) for v, hi in
                                  zip(fam.nominal, values.max(axis=0), strict=True)])
    for j, p in enumerate(names):
        if steps[j] <= 1.0:
            raise checks.invalid(f"bank.step.{p}", steps[j], "must be > 1")
        lo, hi = float(values[:, j].min()), float(values[:, j].max())
        if lower[j] > lo:
            raise checks.invalid(f"bank.min.{p}", lower[j], f"above a hypothesis {p} = {lo!r}")
        if upper[j] < hi:
            raise checks.invalid(f"bank.max.{p}", upper[j], f"below a hypothesis {p} = {hi!r}")
    return BankRule(steps=steps, lower=lower, upper=upper, **shared)


#: Keys of another model's [plant] table that are pac's, not the factory's.
_PLANT_OWN = ("u_max", "truth", "substeps")


def _base(source: str, spec: str) -> Path | None:
    """The folder a ``file.py:function`` spec is relative to: the scenario file's (None for
    another spec, which names the same function from anywhere)."""
    if not source or source.startswith("builtin:") or ".py:" not in spec:
        return None
    return Path(source).resolve().parent


@functools.lru_cache(maxsize=64)
def factory_of(spec: str, base: str) -> linear_model.Factory:
    """The factory ``spec`` names (resolved once per spec and folder)."""
    fn: linear_model.Factory = linear_model.resolve(spec, "model.factory",
                                                    Path(base) if base else None)
    return fn


@functools.lru_cache(maxsize=64)
def truth_of(spec: str, base: str) -> linear_model.Derivative:
    """The nonlinear truth ``spec`` names (resolved once per spec and folder)."""
    fn: linear_model.Derivative = linear_model.resolve(
        spec, "plant.truth", Path(base) if base else None, linear_model.BUILTIN_TRUTHS)
    return fn


def model_of(sc: Scenario, theta: tuple[float, ...], where: str = "theta") -> LinearModel:
    """The continuous model of θ = ``theta`` (the values of the family's parameters)."""
    fam = sc.model
    return linear_model.call_factory(factory_of(fam.factory, fam.base), fam.factory,
                                     fam.theta(theta), sc.plant_table(), where)


def models(sc: Scenario, thetas: Array) -> tuple[Array, Array]:
    """Continuous (A (U, n, n), B (U, n)) of every row of ``thetas (U, P)``."""
    ms = [model_of(sc, tuple(row)) for row in thetas]
    return np.stack([m.A for m in ms]), np.stack([m.B[:, 0] for m in ms])


def noise_input(sc: Scenario) -> Array:
    """G (n, q): the plant noise's channels."""
    return np.array(sc.model.noise_input, dtype=float)


def noise_covariance(sc: Scenario) -> Array:
    """Q_d = G Q Gᵀ (n, n): the plant noise of one tick (docs/model-assumptions.md), Q the
    scalar ``noise.Q`` (times the identity over G's columns) or its matrix."""
    G = noise_input(sc)
    if sc.Q_matrix is None:
        out: Array = sc.Q * (G @ G.T)
        return out
    qd: Array = G @ np.array(sc.Q_matrix) @ G.T
    return qd


def measurement_covariance(sc: Scenario) -> Array:
    """R (p, p): the measurement noise's covariance, the scalar ``noise.R`` times the identity
    over the outputs or its matrix."""
    if sc.R_matrix is None:
        out: Array = sc.R * np.eye(sc.model.p)
        return out
    return np.array(sc.R_matrix, dtype=float)


def with_truth(fam: ModelFamily, spec: Any, substeps: Any, extra: Mapping[str, Any],
               source: str) -> ModelFamily:
    """``fam`` with the nonlinear truth ``[plant] truth`` (checked to resolve), its RK4
    ``substeps`` per tick and the other ``[plant]`` keys it reads."""
    spec = checks.string(spec, "plant.truth")
    steps = _checked("plant.substeps", substeps)
    base = _base(source, spec)
    with checks.reported_as(ScenarioError):
        try:
            truth_of(spec, str(base or ""))
        except ModelError as exc:
            raise checks.FieldError(str(exc), "plant.truth") from None
    plant = {**fam.plant_table, **{k: _plant_value(v, f"plant.{k}") for k, v in extra.items()}}
    return replace(fam, truth=spec, substeps=steps, plant=tuple(plant.items()),
                   truth_base=str(base or ""))


def _plant_value(v: Any, path: str) -> Any:
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        raise checks.invalid(path, v, "must be a number or a string")
    return float(v) if isinstance(v, int | float) else v


def _weight(v: Any, path: str, n: int) -> float | tuple[tuple[float, ...], ...]:
    """A cost weight: a number >= 0, or an n × n symmetric positive semi-definite matrix."""
    if not isinstance(v, list):
        return _checked(path, v)
    W = _psd(_matrix(v, path, n), path, v)
    return tuple(tuple(float(x) for x in row) for row in W)


def from_dict(data: dict[str, Any], source: str, model_t: dict[str, Any]) -> Scenario:
    """The :class:`Scenario` of a file whose ``[model] factory`` is not the paper's."""
    invalid, required = checks.invalid, checks.required
    spec = model_t["factory"]
    base = _base(source, spec)

    name, dt, duration = _name_and_ticks(data, source)

    params_raw = required(model_t, "parameters", "model")
    if not isinstance(params_raw, dict) or not params_raw:
        raise invalid("model.parameters", params_raw,
                      "must be a table of the parameters' names and units: { J = \"kg m^2\" }")
    names = tuple(params_raw)
    for p, unit in params_raw.items():
        if not p.isidentifier() or p == "ids":
            raise invalid("model.parameters", p, "a name must be an identifier other than ids")
        if not isinstance(unit, str):
            raise invalid(f"model.parameters.{p}", unit, "must be its unit, as a string")
    units = tuple(str(u) for u in params_raw.values())

    plant_raw = checks.table(data.get("plant", {}), "plant",
                             set(data.get("plant", {})) if isinstance(data.get("plant"), dict)
                             else set())
    u_max = _value(plant_raw, "plant.u_max")
    plant = {k: _plant_value(v, f"plant.{k}") for k, v in plant_raw.items()
             if k not in _PLANT_OWN}

    hyp = checks.table(data.get("hypotheses", {}), "hypotheses", {*names, "ids"})
    lists = [_numbers(required(hyp, p, "hypotheses"), f"hypotheses.{p}") for p in names]
    # the first parameter fastest, as J in the paper's J × C grid
    grid = [tuple(reversed(g)) for g in itertools.product(*reversed(lists))]
    if len(set(grid)) != len(grid):
        dup = next(g for g in grid if grid.count(g) > 1)
        raise ScenarioError("'hypotheses': duplicate hypothesis "
                            f"{dict(zip(names, dup, strict=True))}")
    ids = _hypothesis_ids(hyp, [f"h{i + 1}" for i in range(len(grid))])
    hypotheses = tuple(Hypothesis(i, theta=g) for i, g in zip(ids, grid, strict=True))

    def segment(seg: dict[str, Any], where: str, t0: float) -> Segment:
        theta = linear_model.check_parameters({k: v for k, v in seg.items() if k != "t_start"},
                                              names, where)
        return Segment(t0, theta=tuple(theta.values()))

    truth = _truth(data, duration, {"t_start", *names}, segment)

    if "nominal" in model_t:
        nominal_t = model_t["nominal"]
        if not isinstance(nominal_t, dict):
            raise invalid("model.nominal", nominal_t, "must be a table name = value")
        nominal = tuple(linear_model.check_parameters(nominal_t, names, "model.nominal")
                        .values())
    else:  # the middle of each list: the design point of a bank around it
        nominal = tuple(values[(len(values) - 1) // 2] for values in lists)

    fam = ModelFamily(factory=spec, parameters=names, parameter_units=units,
                      plant=tuple(plant.items()), base=str(base or ""), nominal=nominal)
    with checks.reported_as(ScenarioError):
        try:
            factory_of(spec, fam.base)
        except ModelError as exc:
            raise checks.FieldError(str(exc), "model.factory") from None
    fam = _structure(fam, spec, plant, hypotheses, truth, nominal, dt)
    if "truth" in plant_raw:
        fam = with_truth(fam, plant_raw["truth"],
                         plant_raw.get("substeps", DEFAULT_SUBSTEPS), {}, source)
    elif "substeps" in plant_raw:
        raise invalid("plant.substeps", plant_raw["substeps"], "needs plant.truth")
    n, q = fam.n, len(fam.noise_input[0])

    noise = checks.table(data.get("noise", {}), "noise", _TABLES["noise"])
    Q_raw = _get(noise, "noise.Q")
    Q_matrix = None
    if isinstance(Q_raw, list):
        Qm = _psd(_matrix(Q_raw, "noise.Q", q), "noise.Q", Q_raw)
        if np.max(np.abs(Qm)) > Q_MAX:
            raise invalid("noise.Q", Q_raw, f"entries must be <= {Q_MAX:g}")
        Q, Q_matrix = math.nan, tuple(tuple(float(x) for x in r) for r in Qm)
    else:
        Q = _checked("noise.Q", Q_raw)
    R, R_matrix = _measurement_noise(_get(noise, "noise.R"), fam.p)

    init = checks.table(data.get("initial", {}), "initial", _TABLES["initial"])
    x0 = _numbers(init.get("x0_hat", [0.0] * n), "initial.x0_hat")
    if len(x0) != n:
        raise invalid("initial.x0_hat", x0, f"must have {n} entries ({', '.join(fam.states)})")
    P0 = _covariance(init["P0"], "initial.P0", n) if "P0" in init else np.eye(n)

    cost = checks.table(data.get("cost", {}), "cost", _TABLES["cost"])
    terminal = _weight(_get(cost, "cost.terminal"), "cost.terminal", n)
    state_w = _weight(_get(cost, "cost.state"), "cost.state", n)
    control_w, horizon = _value(cost, "cost.control"), _value(cost, "cost.horizon")

    post = checks.table(data.get("posterior", {}), "posterior", _TABLES["posterior"])
    floor, switch = _posterior(post, len(hypotheses))
    limit, wave, command = _command(
        checks.table(data.get("command", {}), "command", _TABLES["command"]), duration)
    bank_t = checks.table(data.get("bank", {}), "bank", _BANK_KEYS)
    bank = bank_rule(bank_t, dt, fam, hypotheses, floor)

    nan = math.nan
    return Scenario(
        name=name, dt=dt, duration=duration, T=nan, C=nan, gain=nan, J_nominal=nan,
        Q=Q, R=R, x0_hat=tuple(x0), P0=tuple(tuple(float(v) for v in row) for row in P0),
        hypotheses=hypotheses, truth=truth, command=command,
        floor=floor, switch_probability=switch, terminal_weight=terminal,
        state_weight=state_w, control_weight=control_w, horizon=horizon,
        u_max=u_max, command_limit=limit, square_wave=wave, bank=bank,
        description=str(_get(data, "description")), source=source, model=fam,
        Q_matrix=Q_matrix, R_matrix=R_matrix,
    )


def _measurement_noise(v: Any, p: int) -> tuple[float, tuple[tuple[float, ...], ...] | None]:
    """``noise.R``: a variance (times the identity over the p outputs) or a p × p symmetric
    positive definite matrix (S = H P⁻ Hᵀ + R must be invertible). Returns (R, the matrix or
    None); a 1 × 1 matrix is its variance, R is NaN with a larger matrix."""
    if not isinstance(v, list):
        return _checked("noise.R", v), None
    Rm = _psd(_matrix(v, "noise.R", p), "noise.R", v)
    if np.min(np.linalg.eigvalsh(Rm)) < R_MIN or np.max(np.abs(Rm)) > R_MAX:
        raise checks.invalid("noise.R", v, f"eigenvalues must be >= {R_MIN:g} and entries "
                             f"<= {R_MAX:g} (a positive definite covariance)")
    if p == 1:
        return float(Rm[0, 0]), None
    return math.nan, tuple(tuple(float(x) for x in r) for r in Rm)


def _structure(fam: ModelFamily, spec: str, plant: Mapping[str, Any],
               hypotheses: tuple[Hypothesis, ...], truth: tuple[Segment, ...],
               nominal: tuple[float, ...], dt: float) -> ModelFamily:
    """``fam`` with the structure of its models, after the checks of the module docstring:
    every hypothesis's, truth segment's and the nominal model."""
    factory = factory_of(spec, fam.base)
    first: LinearModel | None = None

    def check(theta: tuple[float, ...], where: str, hypothesis: bool) -> None:
        nonlocal first
        try:
            m = linear_model.call_factory(factory, spec, fam.theta(theta), plant, where)
        except ModelError as exc:
            raise checks.FieldError(str(exc), "model.factory") from None
        if first is None:
            first = m
        else:
            for attr in ("states", "units", "reference", "control_unit"):
                if getattr(m, attr) != getattr(first, attr):
                    raise checks.FieldError(
                        f"{where} {fam.theta(theta)}: model.factory {spec!r} returned "
                        f"{attr} {getattr(m, attr)!r}, the first model "
                        f"{getattr(first, attr)!r}: every model must share them",
                        "model.factory")
            for attr in ("G", "H"):
                if getattr(m, attr).shape != getattr(first, attr).shape or not np.array_equal(
                        getattr(m, attr), getattr(first, attr)):
                    raise checks.FieldError(
                        f"{where} {fam.theta(theta)}: model.factory {spec!r} returned "
                        f"{attr} = {getattr(m, attr).tolist()}, the first model "
                        f"{getattr(first, attr).tolist()}: the noise input G and the "
                        "measurement H must not depend on the parameters", "model.factory")
        if hypothesis:
            Phi, Gam = model.discretize_zoh(m.A, m.B[:, 0], dt)
            if not linear_model.controllable(Phi, Gam):
                raise checks.FieldError(
                    f"{where} {fam.theta(theta)}: not controllable from u at dt = {dt!r} "
                    "(rank [Γ, ΦΓ, …] < n): its LQ controller cannot steer every state",
                    "hypotheses")
            if not linear_model.observable(Phi, m.H):
                raise checks.FieldError(
                    f"{where} {fam.theta(theta)}: not observable from y = Hx at dt = {dt!r} "
                    "(rank [H; HΦ; …] < n): its Kalman filter cannot estimate every state",
                    "hypotheses")

    for h in hypotheses:
        check(h.theta, f"hypothesis {h.id!r}", True)
    for i, seg in enumerate(truth):
        check(seg.theta, f"truth[{i}]", False)
    check(nominal, "model.nominal", True)
    assert first is not None
    return replace(fam, states=first.states, state_units=first.units, reference=first.reference,
                   control_unit=first.control_unit,
                   noise_input=tuple(tuple(float(x) for x in r) for r in first.G),
                   measurement=tuple(tuple(float(x) for x in r) for r in first.H))


def model_files(fam: ModelFamily) -> dict[str, bytes]:
    """The files ``fam``'s ``file.py:function`` factory and truth name, by the path the
    scenario gives (relative to its folder), with their bytes: with the scenario's text they
    rebuild the model in another folder (a recording's attachments, docs/outputs.md). A file
    named by an absolute path or one outside the scenario's folder (``..``) is left out: the
    scenario would not find it next to itself."""
    out: dict[str, bytes] = {}
    for spec, base in ((fam.factory, fam.base), (fam.truth, fam.truth_base)):
        name = (spec or "").partition(":")[0]
        if not base or not name.endswith(".py"):
            continue  # a built-in or an importable package.module: nothing to carry
        rel = PurePosixPath(name)
        if rel.is_absolute() or ".." in rel.parts:
            continue
        out[str(rel)] = (Path(base) / rel).read_bytes()
    return out


def nonlinear_step(sc: Scenario) -> Callable[[Array, Array, Array], Array]:
    """x(k+1) without noise of the nonlinear truth: ``step(x (..., n), u (...), theta (P,))``,
    ``substeps`` RK4 steps of dt (:func:`pac.core.linear_model.rk4`)."""
    fam = sc.model
    assert fam.truth is not None
    dxdt = truth_of(fam.truth, fam.truth_base)
    plant = sc.plant_table()

    def step(x: Array, u: Array, theta: Array) -> Array:
        th = fam.theta(tuple(theta))
        return linear_model.rk4(lambda x_, u_: np.asarray(dxdt(x_, u_, th, plant), dtype=float),
                                x, u, sc.dt, fam.substeps)

    return step

