"""A recording as the ``runs.npz`` arrays of docs/architecture.md §6 (M = 1):
:func:`recording_to_arrays` rebuilds one run from the measurements, the truth and the controls
(and a moving bank's Bank messages), so ``pac figures`` can draw from a recording."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pac import wire
from pac.core import Array, BoolArray, model
from pac.core import scenario as scenario_mod
from pac.engine import outputs
from pac.observe import foxglove
from pac.observe.foxglove import KIND_REJECTED, KIND_SAMPLE
from pac.observe.recording_reader import read_recording, recording_scenario
from pac.observe.recording_writer import RecordingError
from pac.observe.telemetry import slot_entry


@dataclass
class _Run:
    """The messages of one run, by tick."""

    measurements: dict[int, wire.Measurement] = field(default_factory=dict)
    truth: dict[int, wire.Truth] = field(default_factory=dict)
    controls: dict[int, list[wire.FusionControl]] = field(default_factory=dict)
    theta: dict[str, dict[str, float]] = field(default_factory=dict)
    duplicates: int = 0
    #: a moving bank: fid -> {first tick: slots} of its Bank messages
    banks: dict[str, dict[int, tuple[wire.BankSlot, ...]]] = field(default_factory=dict)
    moves: dict[str, wire.BankMove] = field(default_factory=dict)  # newcomer id -> its move

    def slots_at(self, k: int, fid: str | None, initial: tuple[wire.BankSlot, ...]
                 ) -> tuple[wire.BankSlot, ...]:
        """The slots of tick k in the bank of replica ``fid`` (else of any replica), from
        ``initial`` at tick 0 on; as the plant's record takes them (plant/service.py)."""
        history = self.banks.get(fid or "") or next(iter(self.banks.values()), {})
        starts = [start for start in history if start <= k]
        return history[max(starts)] if starts else initial


def _collect(path: str | Path) -> tuple[dict[str, _Run], list[str], dict[str, dict[str, int]],
                                         int, tuple[float, float]]:
    runs: dict[str, _Run] = {}
    order: list[str] = []  # runs by their first measurement
    rejected: dict[str, dict[str, int]] = {}  # kind of key -> reason -> count

    def reject(kind: str, reason: str) -> None:
        by_reason = rejected.setdefault(kind, {})
        by_reason[reason] = by_reason.get(reason, 0) + 1

    n, t_first, t_last = 0, math.inf, -math.inf
    for entry in read_recording(path, kinds=(KIND_SAMPLE, KIND_REJECTED)):
        n += 1
        t_first, t_last = min(t_first, entry.t), max(t_last, entry.t)
        if entry.kind == KIND_REJECTED:
            reject(str(entry.data.get("kind")), str(entry.data.get("reason")))
            continue
        try:
            kind = wire.parse_key(entry.topic).kind.value
        except wire.WireError as exc:
            reject("key", exc.reason.value)
            continue
        if kind == wire.KeyKind.PROGRESS.value:  # copies of measurements, for `pac run`
            continue
        try:
            msg = foxglove.from_json(entry.topic, entry.data)
        except wire.WireError as exc:
            reject(kind, exc.reason.value)
            continue
        run_id = getattr(msg, "run", None)
        if run_id is None:
            continue  # an operator command without a run: in psi_cmd of the measurements
        r = runs.setdefault(run_id, _Run())
        if isinstance(msg, wire.Measurement):
            if msg.k in r.measurements:
                r.duplicates += 1
            else:
                r.measurements[msg.k] = msg
            if run_id not in order:
                order.append(run_id)
        elif isinstance(msg, wire.Truth):
            r.truth.setdefault(msg.k, msg)
        elif isinstance(msg, wire.FusionControl):
            r.controls.setdefault(msg.k, []).append(msg)
        elif isinstance(msg, wire.WorkerReport):
            r.theta.setdefault(msg.wid, dict(msg.theta))
        elif isinstance(msg, wire.Bank):
            r.banks.setdefault(msg.fid, {}).setdefault(msg.k, msg.slots)
            if msg.move is not None:
                r.moves.setdefault(msg.move.added.id, msg.move)
    counts = {kind: c for kind, c in sorted(rejected.items())}
    return runs, order, counts, n, (t_first, t_last)


def _initial_bank(r: _Run, sc: scenario_mod.Scenario | None) -> tuple[wire.BankSlot, ...]:
    """A moving bank's slots at tick 0: the scenario's, else its earliest recorded Bank's."""
    if sc is not None:
        return tuple(wire.BankSlot(id=h.id, theta=sc.model.theta(h.theta))
                     for h in sc.hypotheses)
    first = min(((k, slots) for history in r.banks.values() for k, slots in history.items()),
                key=lambda e: e[0])
    return first[1]


def _hypotheses(r: _Run, sc: scenario_mod.Scenario | None) -> list[dict[str, Any]]:
    if sc is not None:
        return [{"id": h.id, "J": h.J, "C": h.C} for h in sc.hypotheses]
    if r.banks:
        return [{"id": s.id, "J": s.theta.get("J"), "C": s.theta.get("C")}
                for s in _initial_bank(r, None)]
    wids = set(r.theta)
    for cs in r.controls.values():
        for c in cs:
            wids.update(c.posterior, c.alive, c.missing)
    hyps = [{"id": w, "J": r.theta.get(w, {}).get("J"), "C": r.theta.get(w, {}).get("C")}
            for w in wids]
    if all(h["J"] is not None for h in hyps):
        return sorted(hyps, key=lambda h: (h["J"], h["id"]))
    return sorted(hyps, key=lambda h: h["id"])


def _segments(t: Array, J_true: Array, C_true: Array, posterior: Array,
              hyps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ``segments`` of §6 (:func:`pac.engine.outputs.segments`) over the recorded ticks;
    a moving bank's (``hyps`` empty) with no true hypothesis: no column is one throughout."""
    unknown = math.nan
    hyp_J = [unknown if h["J"] is None else h["J"] for h in hyps]
    hyp_C = [unknown if h["C"] is None else h["C"] for h in hyps]
    ids = [h["id"] for h in hyps]
    return [outputs.segment_entry(seg, t, ids)
            for seg in outputs.segments(J_true, C_true, posterior[0], hyp_J, hyp_C)]


def _slot_arrays(r: _Run, initial: tuple[wire.BankSlot, ...], k0: int,
                 applied: list[wire.FusionControl | None], n: int
                 ) -> tuple[Array, BoolArray, Array, dict[str, Array]]:
    """A moving bank's ``posterior`` and ``alive`` (S, N) per slot, ``x_hat`` (S, n) and
    ``bank_J``, ``bank_C`` (1, S, N) (another model's θ: ``bank_theta`` (1, S, N, P)): each
    tick's columns the slots of the bank in force."""
    S, N = len(applied), len(initial)
    post, alive = np.full((S, N), math.nan), np.zeros((S, N), dtype=bool)
    names = tuple(initial[0].theta)
    x_hat, theta = np.full((S, n), math.nan), np.full((S, N, len(names)), math.nan)
    for i, c in enumerate(applied):
        slots = r.slots_at(k0 + i, None if c is None else c.fid, initial)
        if len(slots) != N:
            raise ValueError(f"the bank of tick {k0 + i} has {len(slots)} slots, not {N}")
        theta[i] = [[s.theta.get(p, math.nan) for p in names] for s in slots]
        p, a, x = outputs.control_arrays(
            [s.id for s in slots], [None if c is None else (c.posterior, c.alive, c.x)],
            first_tick=k0 + i, n=n)
        post[i], alive[i], x_hat[i] = p[0], a[0], x[0]
    if names == ("J", "C"):
        return post, alive, x_hat, {"bank_J": theta[None, ..., 0], "bank_C": theta[None, ..., 1]}
    return post, alive, x_hat, {"bank_theta": theta[None]}


def _moves(r: _Run, dt: float) -> list[dict[str, Any]]:
    """``summary["bank"]["moves"]`` of docs/outputs.md (run 0), in the order decided."""
    return [{"run": 0, "k": m.k, "t_s": m.k * dt, "kind": m.kind, "index": m.index,
             "added": slot_entry(m.added), "retired": slot_entry(m.retired)}
            for m in sorted(r.moves.values(), key=lambda m: m.k)]


def _true_C(sc: scenario_mod.Scenario | None, k0: int, J_true: Array) -> Array:
    """C(k) of the recorded ticks k0, k0 + 1, ...: the scenario's where its J is the recorded
    truth's (a ``Truth`` carries J alone), else NaN (not known)."""
    S = J_true.shape[0]
    if sc is None:
        return np.full(S, math.nan)
    J_sc, C_sc = sc.with_duration((k0 + S) * sc.dt).true_parameters()
    return np.where(J_sc[k0:] == J_true, C_sc[k0:], math.nan)


def recording_to_arrays(path: str | Path, scenario: scenario_mod.Scenario | str | Path | None
                        = None, *, run: str | None = None, run_model_code: bool = False
                        ) -> tuple[dict[str, Array], dict[str, Any]]:
    """The ``runs.npz`` arrays of docs/architecture.md §6 (M = 1) and a summary, rebuilt from a
    recording.

    Per tick k of the run (from its first to its last recorded measurement):

    * ``t, z, psi_cmd`` from measurement k; ``x_true, J_true`` from the truth of tick k;
    * ``u[0, k]``, applied over [k, k+1): ``u_applied`` of measurement k+1, else (last tick)
      the first control for k, else the held u(k−1);
    * the applied control of tick k is the first control for k whose ``u``, saturated by the
      scenario's ``u_max`` as the plant does, equals that (the first control for k when
      measurement k+1 is absent); ``posterior``, ``x_hat``,
      ``alive`` (S, H), ``fallback`` and ``applied_fid`` come from it. A tick without one
      is ``missed`` and, as in the plant's own record, a gap: NaN ``x_hat`` and
      ``posterior``, ``alive`` False (``summary["ticks_without_control"]`` counts them, with
      the ticks missing from the recording);
    * hypothesis order: the scenario's, else by θ's J (then id), else by id;
    * a moving bank (a recorded Bank, or the scenario's ``[bank] moving``): the columns are
      slots, as in the plant's record — ``posterior`` and ``alive`` per slot, ``bank_J`` and
      ``bank_C`` (1, S, N) the θ of slot n at tick k, from the Bank in force of the replica
      whose control was applied (the scenario's bank, else the first Bank, before any);
      ``summary["bank"]["moves"]`` every recorded move (docs/outputs.md);
    * ``summary["segments"]``: :func:`pac.engine.outputs.segments` of the truth's J and, where
      the scenario's J is the truth's, the scenario's C (a ``Truth`` carries J alone);
    * ``u_desired``: :func:`pac.engine.loops.desired_control` when the scenario is known (the
      argument, else the recording's ``scenario.toml``) and the recording starts at tick 0
      with no gap; zeros otherwise (``summary["u_desired_known"]`` says which).

    Ticks missing from the recording get NaN (``summary["missing_ticks"]``).

    Parameters
    ----------
    path
        The MCAP file.
    scenario
        A :class:`~pac.core.scenario.Scenario`, or a name/path for :func:`pac.core.scenario.load`.
    run
        The run to rebuild; needed when the recording holds several (runs with a
        measurement), else its one run.
    run_model_code
        Load the model files the recording carries, running their code
        (:func:`~pac.observe.recording_reader.recording_scenario`); without it such a
        recording is refused unless ``scenario`` is given.

    Raises
    ------
    RecordingError
        No measurement (of ``run``), several runs and no ``run`` (naming them), a recording
        that carries model code without ``run_model_code``, or a recording that does not fit
        the scenario.
    """
    if isinstance(scenario, (str, Path)):
        sc: scenario_mod.Scenario | None = scenario_mod.load(scenario)
    else:
        sc = scenario if scenario is not None else recording_scenario(
            path, run_model_code=run_model_code)
    runs, order, rejected, n_samples, (t_first, t_last) = _collect(path)
    if not order:
        raise RecordingError(f"{path}: no valid measurement recorded")
    if run is None and len(order) > 1:
        raise RecordingError(f"{path}: {len(order)} runs recorded ({', '.join(order)}): "
                             f"choose one (pac figures --run RUN_ID)")
    run_id = order[0] if run is None else run
    if run_id not in runs or not runs[run_id].measurements:
        raise RecordingError(f"{path}: no measurement of run {run_id!r} (runs: {order})")
    r = runs[run_id]
    hyps = _hypotheses(r, sc)
    ids = [h["id"] for h in hyps]
    moving = bool(r.banks) or (sc is not None and sc.bank.moving)
    k0, k1 = min(r.measurements), max(r.measurements)
    S = k1 - k0 + 1
    nan = math.nan
    t = np.full(S, nan)
    u, psi, J_true = np.full(S, nan), np.full(S, nan), np.full(S, nan)
    first = next(iter(r.truth.values()), None)
    first_m = next(iter(r.measurements.values()))
    p = sc.model.p if sc is not None else len(first_m.outputs)
    z = np.full((S, p), nan)
    n = sc.model.n if sc is not None else 3 if first is None else len(first.x)
    x_true = np.full((S, n), nan)
    params = sc.model.parameters if sc is not None else ()
    theta_true = np.full((S, len(params)), nan)  # the truth's θ by the scenario's parameters
    applied: list[wire.FusionControl | None] = []
    meas = r.measurements
    u_max = sc.u_max if sc is not None else None
    for i in range(S):
        k = k0 + i
        m = meas.get(k)
        if m is not None:
            t[i], psi[i] = m.t, m.psi_cmd
            if len(m.outputs) == p:
                z[i] = m.outputs
        tr = r.truth.get(k)
        if tr is not None:
            x_true[i], J_true[i] = tr.x, tr.theta.get("J", nan)
            theta_true[i] = [tr.theta.get(name, nan) for name in params]
        nxt = meas.get(k + 1)
        cands = r.controls.get(k, [])
        if nxt is not None:
            u[i] = nxt.u_applied
            chosen = next(
                (c for c in cands if model.saturate(c.u, u_max) == nxt.u_applied), None)
        else:
            chosen = cands[0] if cands else None
            if chosen is not None:
                u[i] = model.saturate(chosen.u, u_max)
            elif m is not None:
                u[i] = m.u_applied  # the plant holds u(k-1)
        applied.append(chosen)
    controls = [None if c is None else (c.posterior, c.alive, c.x) for c in applied]
    bank: dict[str, Array] = {}
    try:
        if not moving:
            post, alive, x_hat = outputs.control_arrays(ids, controls, first_tick=k0)
        else:
            post, alive, x_hat, bank = _slot_arrays(r, _initial_bank(r, sc), k0, applied, n)
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    missed = np.array([c is None for c in applied], dtype=bool)
    fallback = np.array([c is not None and c.fallback for c in applied], dtype=bool)
    fid = np.array(["" if c is None else c.fid for c in applied], dtype=object)
    missing_ticks = [k0 + i for i in range(S) if (k0 + i) not in meas]
    if missing_ticks:
        known = np.flatnonzero(np.isfinite(t))
        t = np.interp(np.arange(S), known, t[known])

    arrays: dict[str, NDArray[Any]] = {
        "t": t, "z": (z[:, 0] if p == 1 else z)[None], "u": u[None],
        "u_desired": np.zeros((1, S)),
        "x_true": x_true[None], "x_hat": x_hat[None], "posterior": post[None],
        "J_true": J_true, "psi_cmd": psi, "alive": alive, "missed": missed,
        "fallback": fallback, "applied_fid": fid.astype(str), **bank,
    }
    if sc is not None:
        dt = sc.dt
    else:
        dt = round(float(np.median(np.diff(t))), 12) if S > 1 else nan
    notes: list[str] = []
    u_desired_known = False
    if sc is not None:
        u_desired_known = _add_model(arrays, theta_true, sc, k0, missing_ticks, notes)
    summary: dict[str, Any] = {
        "scenario": sc.name if sc is not None else "unknown",
        "engine": "distributed", "source": "recording", "recording": str(path),
        "run": run_id, "runs": order, "mc": 1, "steps": S, "dt_s": dt, "seed": None,
        "first_tick": k0, "hypotheses": hyps,
        "segments": _segments(t, J_true, _true_C(sc, k0, J_true), arrays["posterior"],
                              [] if moving else hyps),
        "missing_ticks": missing_ticks, "missed_ticks": int(missed.sum()),
        "fallback_ticks": int(fallback.sum()), "duplicate_measurements": r.duplicates,
        "rejected": rejected, "samples": n_samples,
        "recorded_s": max(0.0, t_last - t_first), "u_desired_known": u_desired_known,
        "notes": notes,
        **({"bank": {"moves": _moves(r, dt)}} if moving else {}),
    }
    summary["ticks_without_control"] = int((~outputs.control_ticks(x_hat[None])).sum())
    err2 = (x_true[:, 0] - x_hat[:, 0]) ** 2
    known = np.isfinite(err2)  # a control and the truth
    summary["heading_estimate_mse_deg2"] = float(np.mean(err2[known])) if known.any() else None
    summary["control_rms_error_vs_known_J_V"] = None
    if sc is not None and u_desired_known:
        # the same summary as `pac run` writes, from the same arrays
        from pac.engine.summary import summarize

        sc_s = sc if S == sc.steps else sc.with_duration(S * sc.dt)
        summary.update(summarize(sc_s, arrays, engine="distributed", mc=1, seed=0,
                                 wall_s=summary["recorded_s"]))
        summary["seed"] = None  # not carried by the protocol
    return arrays, summary


def _add_model(arrays: dict[str, Array], theta_true: Array, sc: scenario_mod.Scenario,
               k0: int, missing_ticks: list[int], notes: list[str]) -> bool:
    """Add u_desired and the model arrays of §6 when the recording fits the scenario: its
    truth's J (the paper's model; ``theta_true (S, P)`` by parameter for another) and
    command are the scenario's."""
    from pac.engine import loops

    S = arrays["t"].shape[0]
    if k0 != 0 or missing_ticks:
        notes.append("u_desired unknown: the recording does not start at tick 0 or has gaps")
        return False
    t_sc = np.arange(S) * sc.dt
    if not np.allclose(arrays["t"], t_sc, rtol=0.0, atol=1e-9 * sc.dt * max(S, 1)):
        raise RecordingError(f"the recording's tick times are not k·dt of scenario "
                             f"{sc.name!r} (dt = {sc.dt})")
    sc_s = sc if S == sc.steps else sc.with_duration(S * sc.dt)
    J_sc = sc_s.true_parameters()[0]
    truth_differs = (not np.allclose(arrays["J_true"], J_sc, rtol=1e-12, equal_nan=False)
                     if sc.theta_is_J_C else
                     not np.allclose(theta_true, sc_s.true_theta(), rtol=1e-12, equal_nan=False))
    if truth_differs:
        notes.append(f"u_desired unknown: the truth's J differs from scenario {sc.name!r}")
        return False
    if not np.array_equal(arrays["psi_cmd"], sc_s.psi_cmd()):
        notes.append("u_desired unknown: the heading command differs from the scenario's "
                     "schedule (operator commands)")
        return False
    arrays["u_desired"] = loops.desired_control(sc_s, arrays["z"], arrays["u"])
    arrays.update(outputs.model_arrays(sc_s, loops.reference_bank(sc_s)))
    return True
