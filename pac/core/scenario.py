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

from pac.core import checks

Array = NDArray[np.float64]


#: Units of a scenario's quantities (docs/model-assumptions.md, "units"): J0 = 2560 is the
#: paper's, in lb·ft² (§II); C has J's unit per second, as in the factor J s + C of eq. (1).
UNITS = {"t": "s", "heading": "deg", "u": "V", "J": "lb·ft²", "C": "lb·ft²/s"}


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
    """Every parameter of a run. Times in seconds, heading in degrees, control in volts, J in
    lb·ft², C in lb·ft²/s (:data:`UNITS`).

    ``u_max`` is the actuator limit [V]: the vehicle applies clip(u, −u_max, u_max)
    (:func:`pac.core.model.saturate`); None, the default and the paper's case, for none.
    ``command_limit`` [deg] bounds every heading command, scheduled or from an operator:
    |ψ_cmd| ≤ command_limit. ``square_wave`` is (amplitude, switch_every) when the file gives
    the command as a square wave (None for explicit ``steps``): over a longer duration it
    keeps switching.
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
    square_wave: tuple[float, float] | None = None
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
        """The same scenario over another length, the one way every duration override is
        applied (``load(spec, duration)``, ``--duration``, chaos runs): truth segments and
        command steps past the end drop out; over a longer run the last truth segment lasts,
        a square-wave command keeps switching to the end and explicit steps hold the last."""
        with checks.reported_as(ScenarioError):
            duration = checks.positive(duration, "duration")
        truth = tuple(s for s in self.truth if s.t_start < duration) or self.truth[:1]
        if self.square_wave is not None:
            command = square_wave(*self.square_wave, duration)
        else:
            command = tuple(c for c in self.command if c[0] < duration) or self.command[:1]
        return replace(self, duration=duration, truth=truth, command=command)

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


def _numbers(v: Any, path: str) -> list[float]:
    if not isinstance(v, list) or not v:
        raise checks.invalid(path, v, "must be a non-empty list of numbers")
    return [checks.number(x, f"{path}[{i}]") for i, x in enumerate(v)]


def _nonneg(v: Any, path: str) -> float:
    return checks.number(v, path, ge=0.0)


def square_wave(amplitude: float, every: float, duration: float
                ) -> tuple[tuple[float, float], ...]:
    """±amplitude switching every ``every`` seconds from +amplitude at t = 0, over
    ``duration``: the (t, heading) steps."""
    n = math.ceil(duration / every - 1e-9)
    return tuple((i * every, amplitude if i % 2 == 0 else -amplitude) for i in range(n))


def from_dict(data: dict[str, Any], source: str = "") -> Scenario:
    """Build and validate a :class:`Scenario` from the parsed TOML mapping."""
    with checks.reported_as(ScenarioError):
        return _from_dict(data, source)


def _from_dict(data: dict[str, Any], source: str) -> Scenario:
    invalid, positive, required = checks.invalid, checks.positive, checks.required
    checks.table(data, "", _TOP)
    sec = {s: checks.table(data.get(s, {}), s, keys) for s, keys in _SECTIONS.items()}

    name = str(data.get("name", Path(source).stem or "scenario"))
    dt = positive(required(data, "dt", ""), "dt")
    duration = positive(required(data, "duration", ""), "duration")
    if duration < dt:
        raise invalid("duration", duration, f"shorter than dt = {dt!r}")

    plant = sec["plant"]
    T = positive(required(plant, "T", "plant"), "plant.T")
    C = positive(required(plant, "C", "plant"), "plant.C")
    gain = positive(required(plant, "gain", "plant"), "plant.gain")
    J_nominal = positive(required(plant, "J_nominal", "plant"), "plant.J_nominal")
    u_max = positive(plant["u_max"], "plant.u_max") if "u_max" in plant else None

    noise = sec["noise"]
    Q = _nonneg(required(noise, "Q", "noise"), "noise.Q")
    R = positive(required(noise, "R", "noise"), "noise.R")

    init = sec["initial"]
    x0 = _numbers(init.get("x0_hat", [0.0, 0.0, 0.0]), "initial.x0_hat")
    if len(x0) != 3:
        raise invalid("initial.x0_hat", x0, "must have 3 entries")
    P0_raw = init.get("P0", [[1.0, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    if not isinstance(P0_raw, list) or len(P0_raw) != 3:
        raise invalid("initial.P0", P0_raw, "must be a 3x3 matrix")
    P0 = np.array([_numbers(r, f"initial.P0[{i}]") for i, r in enumerate(P0_raw)])
    if P0.shape != (3, 3):
        raise invalid("initial.P0", P0_raw, "must be a 3x3 matrix")
    if not np.allclose(P0, P0.T) or np.min(np.linalg.eigvalsh(0.5 * (P0 + P0.T))) < -1e-12:
        raise invalid("initial.P0", P0_raw, "covariance must be symmetric positive semi-definite")

    cost = sec["cost"]
    terminal = _nonneg(cost.get("terminal", 50.0), "cost.terminal")
    state_w = _nonneg(cost.get("state", 1.0), "cost.state")
    control_w = positive(cost.get("control", 1.0), "cost.control")
    horizon = checks.choice(cost.get("horizon", "finite"), "cost.horizon", ("finite", "steady"))

    hyp = sec["hypotheses"]
    if "J" in hyp and "J_factors" in hyp:
        raise ScenarioError("fields 'hypotheses.J' and 'hypotheses.J_factors' exclude each other")
    if "J" in hyp:
        Js = _numbers(hyp["J"], "hypotheses.J")
    elif "J_factors" in hyp:
        Js = [J_nominal * f for f in _numbers(hyp["J_factors"], "hypotheses.J_factors")]
    else:
        raise ScenarioError("missing field 'hypotheses.J'")
    Cs = _numbers(hyp.get("C", [C]), "hypotheses.C")
    for i, v in enumerate(Js):
        positive(v, f"hypotheses.J[{i}]")
    for i, v in enumerate(Cs):
        positive(v, f"hypotheses.C[{i}]")
    grid = [(j, c) for c in Cs for j in Js]
    if len(set(grid)) != len(grid):
        dup = next(g for g in grid if grid.count(g) > 1)
        raise ScenarioError(f"'hypotheses': duplicate hypothesis J={dup[0]}, C={dup[1]}")
    default_ids = (
        [f"j{i + 1}" for i in range(len(grid))]
        if len(Cs) == 1
        else [f"j{i % len(Js) + 1}c{i // len(Js) + 1}" for i in range(len(grid))]
    )
    ids = hyp.get("ids", default_ids)
    if not isinstance(ids, list) or len(ids) != len(grid):
        raise invalid("hypotheses.ids", ids, f"must list {len(grid)} ids")
    for i, wid in enumerate(ids):
        checks.identifier(wid, f"hypotheses.ids[{i}]")
    if len(set(ids)) != len(ids):
        raise invalid("hypotheses.ids", ids, "duplicate id")
    hypotheses = tuple(Hypothesis(i, j, c) for i, (j, c) in zip(ids, grid, strict=True))

    post = sec["posterior"]
    floor = _nonneg(post.get("floor", 1e-3), "posterior.floor")
    if floor * len(hypotheses) >= 1:
        raise invalid("posterior.floor", floor, f"must be < 1/{len(hypotheses)} (hypotheses)")
    switch = checks.number(post.get("switch_probability", 0.0), "posterior.switch_probability",
                           ge=0.0, lt=1.0)

    truth_raw = required(data, "truth", "")
    if not isinstance(truth_raw, list) or not truth_raw:
        raise invalid("truth", truth_raw, "must be a list of [[truth]] tables")
    truth = []
    for i, seg in enumerate(truth_raw):
        where = f"truth[{i}]"
        checks.table(seg, where, {"t_start", "J", "C"})
        t0 = _nonneg(required(seg, "t_start", where), f"{where}.t_start")
        if t0 >= duration:
            raise invalid(f"{where}.t_start", t0, f"outside the run (duration {duration})")
        truth.append(Segment(t0, positive(required(seg, "J", where), f"{where}.J"),
                             positive(seg.get("C", C), f"{where}.C")))
    if truth[0].t_start != 0.0:
        raise invalid("truth[0].t_start", truth[0].t_start, "must be 0")
    for i in range(1, len(truth)):
        if truth[i].t_start <= truth[i - 1].t_start:
            raise invalid(f"truth[{i}].t_start", truth[i].t_start, "must increase")

    cmd = sec["command"]
    limit = positive(cmd.get("limit", 180.0), "command.limit")
    wave: tuple[float, float] | None = None
    if "steps" in cmd:
        if "amplitude" in cmd or "switch_every" in cmd:
            raise ScenarioError("field 'command.steps' excludes 'amplitude'/'switch_every'")
        steps_raw = cmd["steps"]
        if not isinstance(steps_raw, list) or not steps_raw:
            raise invalid("command.steps", steps_raw, "must list [t, heading]")
        steps: list[tuple[float, float]] = []
        for i, st in enumerate(steps_raw):
            where = f"command.steps[{i}]"
            if not isinstance(st, list) or len(st) != 2:
                raise invalid(where, st, "must be [t, heading]")
            t0 = _nonneg(st[0], f"{where}[0]")
            if t0 >= duration:
                raise invalid(where, st, f"time outside the run (duration {duration})")
            if steps and t0 <= steps[-1][0]:
                raise invalid(where, st, "times must increase")
            psi = checks.number(st[1], f"{where}[1]")
            if abs(psi) > limit:
                raise invalid(where, st, f"heading outside ±{limit} (command.limit)")
            steps.append((t0, psi))
        if steps[0][0] != 0.0:
            steps.insert(0, (0.0, 0.0))
        command = tuple(steps)
    else:
        amp = checks.number(cmd.get("amplitude", 10.0), "command.amplitude")
        if abs(amp) > limit:
            raise invalid("command.amplitude", amp, f"outside ±{limit} (command.limit)")
        wave = (amp, positive(cmd.get("switch_every", 10.0), "command.switch_every"))
        command = square_wave(*wave, duration)

    return Scenario(
        name=name, dt=dt, duration=duration, T=T, C=C, gain=gain, J_nominal=J_nominal,
        Q=Q, R=R, x0_hat=(x0[0], x0[1], x0[2]),
        P0=tuple(tuple(float(v) for v in row) for row in P0),
        hypotheses=hypotheses, truth=tuple(truth), command=command,
        floor=floor, switch_probability=switch, terminal_weight=terminal,
        state_weight=state_w, control_weight=control_w, horizon=horizon,
        u_max=u_max, command_limit=limit, square_wave=wave,
        description=str(data.get("description", "")), source=source,
    )
