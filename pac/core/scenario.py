"""Scenarios: every parameter of a run, loaded from TOML and validated.

Built-in scenarios live in ``pac/core/scenarios/<name>.toml`` (``sim1``, ``sim2``, paper §IV); users
write their own files in the same format (docs/model-assumptions.md explains every choice).
Bad input raises :class:`ScenarioError` naming the field and the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomllib
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the field and the offending value."""


@dataclass(frozen=True)
class Hypothesis:
    """One partition θ_i of the parameter space: a value of (J, C)."""

    id: str
    J: float
    C: float


@dataclass(frozen=True)
class Segment:
    """A stretch of constant true parameters starting at ``t_start`` seconds."""

    t_start: float
    J: float
    C: float


@dataclass(frozen=True)
class Scenario:
    """Every parameter of a run. Times in seconds, heading in degrees, control in volts.

    ``u_max`` is the actuator limit [V]: the vehicle applies clip(u, −u_max, u_max)
    (:func:`pac.core.model.saturate`); None, the default and the paper's case, for none.
    ``command_limit`` [deg] bounds every heading command, scheduled or from an operator:
    |ψ_cmd| ≤ command_limit.
    """

    name: str
    dt: float
    duration: float
    T: float
    C: float
    gain: float
    J_nominal: float
    Q: float
    R: float
    x0_hat: tuple[float, float, float]
    P0: tuple[tuple[float, ...], ...]
    hypotheses: tuple[Hypothesis, ...]
    truth: tuple[Segment, ...]
    command: tuple[tuple[float, float], ...]
    floor: float = 1e-3
    switch_probability: float = 0.0
    terminal_weight: float = 50.0
    state_weight: float = 1.0
    control_weight: float = 1.0
    horizon: str = "finite"
    u_max: float | None = None
    command_limit: float = 180.0
    description: str = ""
    source: str = field(default="", compare=False)

    @property
    def steps(self) -> int:
        """Number of ticks S = duration / dt."""
        return round(self.duration / self.dt)

    @property
    def t(self) -> Array:
        return np.arange(self.steps, dtype=np.float64) * np.float64(self.dt)

    @property
    def hypothesis_ids(self) -> list[str]:
        return [h.id for h in self.hypotheses]

    def with_duration(self, duration: float) -> Scenario:
        """The same scenario over another length; segments and commands past the end drop out."""
        _positive("duration", duration)
        truth = tuple(s for s in self.truth if s.t_start < duration) or self.truth[:1]
        command = tuple(c for c in self.command if c[0] < duration) or self.command[:1]
        return replace(self, duration=float(duration), truth=truth, command=command)

    def tick_of(self, t: float) -> int:
        return math.ceil(t / self.dt - 1e-9)

    def psi_cmd(self) -> Array:
        """Heading command ψ_cmd(k) for every tick (piecewise constant)."""
        out = np.empty(self.steps)
        for t0, psi in self.command:
            out[self.tick_of(t0):] = psi
        return out

    def true_parameters(self) -> tuple[Array, Array]:
        """True (J(k), C(k)) for every tick."""
        J, C = np.empty(self.steps), np.empty(self.steps)
        for seg in self.truth:
            k0 = self.tick_of(seg.t_start)
            J[k0:], C[k0:] = seg.J, seg.C
        return J, C

    @property
    def nominal_index(self) -> int | None:
        for i, h in enumerate(self.hypotheses):
            if math.isclose(h.J, self.J_nominal) and math.isclose(h.C, self.C):
                return i
        return None


# --------------------------------------------------------------------------- loading

_TOP = {"name", "description", "dt", "duration", "plant", "noise", "initial", "cost",
        "hypotheses", "posterior", "truth", "command"}
_SECTIONS = {
    "plant": {"T", "C", "gain", "J_nominal", "u_max"},
    "noise": {"Q", "R"},
    "initial": {"x0_hat", "P0"},
    "cost": {"terminal", "state", "control", "horizon"},
    "hypotheses": {"J", "C", "ids", "J_factors"},
    "posterior": {"floor", "switch_probability"},
    "command": {"amplitude", "switch_every", "steps", "limit"},
}


def builtin_names() -> list[str]:
    files = resources.files("pac.core.scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load(spec: str | Path, duration: float | None = None) -> Scenario:
    """Load a built-in scenario by name (``sim1``) or a TOML file by path, optionally over
    another ``duration`` (see :meth:`Scenario.with_duration`)."""
    sc = _load(spec)
    return sc if duration is None else sc.with_duration(duration)


def _load(spec: str | Path) -> Scenario:
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {str(spec)!r} does not exist")
        text, source = path.read_text(), str(path)
    elif str(spec) in builtin_names():
        text = resources.files("pac.core.scenarios").joinpath(f"{spec}.toml").read_text()
        source = f"builtin:{spec}"
    else:
        raise ScenarioError(
            f"unknown scenario {str(spec)!r}: give a TOML path or one of {builtin_names()}"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    try:
        return from_dict(data, source=source)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def _get(d: dict[str, Any], section: str, key: str, default: Any = ...) -> Any:
    if key in d:
        return d[key]
    if default is ...:
        raise ScenarioError(f"missing field '{section}{key}'")
    return default


def _num(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"field '{name}' = {v!r}: must be a finite number")
    return float(v)


def _positive(name: str, v: Any) -> float:
    x = _num(name, v)
    if x <= 0:
        raise ScenarioError(f"field '{name}' = {v!r}: must be > 0")
    return x


def _nonneg(name: str, v: Any) -> float:
    x = _num(name, v)
    if x < 0:
        raise ScenarioError(f"field '{name}' = {v!r}: must be >= 0")
    return x


def _check_keys(d: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise ScenarioError(f"field '{where}' = {d!r}: must be a table")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ScenarioError(
            f"unknown key '{where + '.' if where else ''}{unknown[0]}' (allowed: {sorted(allowed)})"
        )
    return d


def _num_list(name: str, v: Any) -> list[float]:
    if not isinstance(v, list) or not v:
        raise ScenarioError(f"field '{name}' = {v!r}: must be a non-empty list of numbers")
    return [_num(f"{name}[{i}]", x) for i, x in enumerate(v)]


def from_dict(data: dict[str, Any], source: str = "") -> Scenario:
    """Build and validate a :class:`Scenario` from the parsed TOML mapping."""
    _check_keys(data, _TOP, "")
    sec = {s: _check_keys(data.get(s, {}), keys, s) for s, keys in _SECTIONS.items()}

    name = str(_get(data, "", "name", Path(source).stem or "scenario"))
    dt = _positive("dt", _get(data, "", "dt"))
    duration = _positive("duration", _get(data, "", "duration"))
    if duration < dt:
        raise ScenarioError(f"field 'duration' = {duration!r}: shorter than dt = {dt!r}")

    plant = sec["plant"]
    T = _positive("plant.T", _get(plant, "plant.", "T"))
    C = _positive("plant.C", _get(plant, "plant.", "C"))
    gain = _positive("plant.gain", _get(plant, "plant.", "gain"))
    J_nominal = _positive("plant.J_nominal", _get(plant, "plant.", "J_nominal"))
    u_max = _positive("plant.u_max", plant["u_max"]) if "u_max" in plant else None

    noise = sec["noise"]
    Q = _nonneg("noise.Q", _get(noise, "noise.", "Q"))
    R = _positive("noise.R", _get(noise, "noise.", "R"))

    init = sec["initial"]
    x0 = _num_list("initial.x0_hat", _get(init, "initial.", "x0_hat", [0.0, 0.0, 0.0]))
    if len(x0) != 3:
        raise ScenarioError(f"field 'initial.x0_hat' = {x0!r}: must have 3 entries")
    P0_raw = _get(init, "initial.", "P0", [[1.0, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    if not isinstance(P0_raw, list) or len(P0_raw) != 3:
        raise ScenarioError(f"field 'initial.P0' = {P0_raw!r}: must be a 3x3 matrix")
    P0 = np.array([_num_list(f"initial.P0[{i}]", r) for i, r in enumerate(P0_raw)])
    if P0.shape != (3, 3):
        raise ScenarioError(f"field 'initial.P0' = {P0_raw!r}: must be a 3x3 matrix")
    if not np.allclose(P0, P0.T) or np.min(np.linalg.eigvalsh(0.5 * (P0 + P0.T))) < -1e-12:
        raise ScenarioError(
            f"field 'initial.P0' = {P0_raw!r}: covariance must be symmetric positive semi-definite"
        )

    cost = sec["cost"]
    terminal = _nonneg("cost.terminal", cost.get("terminal", 50.0))
    state_w = _nonneg("cost.state", cost.get("state", 1.0))
    control_w = _positive("cost.control", cost.get("control", 1.0))
    horizon = cost.get("horizon", "finite")
    if horizon not in ("finite", "steady"):
        raise ScenarioError(f"field 'cost.horizon' = {horizon!r}: must be 'finite' or 'steady'")

    hyp = sec["hypotheses"]
    if "J" in hyp and "J_factors" in hyp:
        raise ScenarioError("fields 'hypotheses.J' and 'hypotheses.J_factors' exclude each other")
    if "J" in hyp:
        Js = _num_list("hypotheses.J", hyp["J"])
    elif "J_factors" in hyp:
        Js = [J_nominal * f for f in _num_list("hypotheses.J_factors", hyp["J_factors"])]
    else:
        raise ScenarioError("missing field 'hypotheses.J'")
    Cs = _num_list("hypotheses.C", hyp.get("C", [C]))
    for i, v in enumerate(Js):
        _positive(f"hypotheses.J[{i}]", v)
    for i, v in enumerate(Cs):
        _positive(f"hypotheses.C[{i}]", v)
    grid = [(j, c) for c in Cs for j in Js]
    if len(set(grid)) != len(grid):
        dup = next(g for g in grid if grid.count(g) > 1)
        raise ScenarioError(f"field 'hypotheses' has a duplicate hypothesis J={dup[0]}, C={dup[1]}")
    default_ids = (
        [f"j{i + 1}" for i in range(len(grid))]
        if len(Cs) == 1
        else [f"j{i % len(Js) + 1}c{i // len(Js) + 1}" for i in range(len(grid))]
    )
    ids = hyp.get("ids", default_ids)
    if not isinstance(ids, list) or len(ids) != len(grid) or not all(
        isinstance(s, str) and s.replace("_", "").replace("-", "").isalnum() for s in ids
    ):
        raise ScenarioError(
            f"field 'hypotheses.ids' = {ids!r}: must list {len(grid)} alphanumeric names"
        )
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"field 'hypotheses.ids' = {ids!r}: duplicate id")
    hypotheses = tuple(Hypothesis(i, j, c) for i, (j, c) in zip(ids, grid, strict=True))

    post = sec["posterior"]
    floor = _nonneg("posterior.floor", post.get("floor", 1e-3))
    if floor * len(hypotheses) >= 1:
        raise ScenarioError(
            f"field 'posterior.floor' = {floor!r}: must be < 1/{len(hypotheses)} (hypotheses)"
        )
    switch = _nonneg("posterior.switch_probability", post.get("switch_probability", 0.0))
    if switch >= 1:
        raise ScenarioError(f"field 'posterior.switch_probability' = {switch!r}: must be < 1")

    truth_raw = _get(data, "", "truth")
    if not isinstance(truth_raw, list) or not truth_raw:
        raise ScenarioError(f"field 'truth' = {truth_raw!r}: must be a list of [[truth]] tables")
    truth = []
    for i, seg in enumerate(truth_raw):
        _check_keys(seg, {"t_start", "J", "C"}, f"truth[{i}]")
        t0 = _nonneg(f"truth[{i}].t_start", _get(seg, f"truth[{i}].", "t_start"))
        if t0 >= duration:
            raise ScenarioError(
                f"field 'truth[{i}].t_start' = {t0!r}: outside the run (duration {duration})"
            )
        truth.append(Segment(
            t0,
            _positive(f"truth[{i}].J", _get(seg, f"truth[{i}].", "J")),
            _positive(f"truth[{i}].C", seg.get("C", C)),
        ))
    if truth[0].t_start != 0.0:
        raise ScenarioError(f"field 'truth[0].t_start' = {truth[0].t_start!r}: must be 0")
    for i in range(1, len(truth)):
        if truth[i].t_start <= truth[i - 1].t_start:
            raise ScenarioError(
                f"field 'truth[{i}].t_start' = {truth[i].t_start!r}: must increase"
            )

    cmd = sec["command"]
    limit = _positive("command.limit", cmd.get("limit", 180.0))
    if "steps" in cmd:
        if "amplitude" in cmd or "switch_every" in cmd:
            raise ScenarioError("field 'command.steps' excludes 'amplitude'/'switch_every'")
        steps_raw = cmd["steps"]
        if not isinstance(steps_raw, list) or not steps_raw:
            raise ScenarioError(f"field 'command.steps' = {steps_raw!r}: must list [t, heading]")
        command: list[tuple[float, float]] = []
        for i, st in enumerate(steps_raw):
            if not isinstance(st, list) or len(st) != 2:
                raise ScenarioError(f"field 'command.steps[{i}]' = {st!r}: must be [t, heading]")
            t0 = _nonneg(f"command.steps[{i}][0]", st[0])
            if t0 >= duration:
                raise ScenarioError(
                    f"field 'command.steps[{i}]' = {st!r}: time outside the run "
                    f"(duration {duration})"
                )
            if command and t0 <= command[-1][0]:
                raise ScenarioError(f"field 'command.steps[{i}]' = {st!r}: times must increase")
            psi = _num(f"command.steps[{i}][1]", st[1])
            if abs(psi) > limit:
                raise ScenarioError(
                    f"field 'command.steps[{i}]' = {st!r}: heading outside ±{limit} "
                    "(command.limit)"
                )
            command.append((t0, psi))
        if command[0][0] != 0.0:
            command.insert(0, (0.0, 0.0))
    else:
        amp = _num("command.amplitude", cmd.get("amplitude", 10.0))
        if abs(amp) > limit:
            raise ScenarioError(
                f"field 'command.amplitude' = {amp!r}: outside ±{limit} (command.limit)"
            )
        every = _positive("command.switch_every", cmd.get("switch_every", 10.0))
        n = math.ceil(duration / every - 1e-9)
        command = [(i * every, amp if i % 2 == 0 else -amp) for i in range(n)]

    return Scenario(
        name=name, dt=dt, duration=duration, T=T, C=C, gain=gain, J_nominal=J_nominal,
        Q=Q, R=R, x0_hat=(x0[0], x0[1], x0[2]),
        P0=tuple(tuple(float(v) for v in row) for row in P0),
        hypotheses=hypotheses, truth=tuple(truth), command=tuple(command),
        floor=floor, switch_probability=switch, terminal_weight=terminal,
        state_weight=state_w, control_weight=control_w, horizon=horizon,
        u_max=u_max, command_limit=limit,
        description=str(data.get("description", "")), source=source,
    )
