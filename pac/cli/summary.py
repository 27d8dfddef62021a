"""The end-of-run summary that ``pac simulate``, ``pac run`` and ``pac demo`` print: one
format for the in-process engine and the distributed loop (``summary.json``,
docs/architecture.md §6), the loop's own rows only where the run has them."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rich.console import Console
from rich.table import Table


def plural(n: int, word: str) -> str:
    """``1 run``, ``2 runs``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def seconds(v: float | None) -> str:
    """A time of ``summary.json`` in seconds (None: never)."""
    return "never" if v is None else f"{v:.1f} s"


def identification(seg: Mapping[str, Any]) -> str:
    """When the true hypothesis of a segment became the largest and reached 0.9 — for a
    moving bank (no fixed true hypothesis) when the mass of the slots near the true J did."""
    largest, to_09 = seg.get("time_to_largest_s"), seg.get("time_to_p90_s")
    second = "never reached 0.9" if to_09 is None else f"≥ 0.9 after {seconds(to_09)}"
    if seg.get("true_id") is None:
        return f"their mass {second}"
    first = "never the largest" if largest is None else f"largest after {seconds(largest)}"
    return f"{first}, {second}"


def headline(s: Mapping[str, Any], out_dir: str) -> str:
    """What ran, how long it took and where its outputs are."""
    return (f"{s['scenario']}: {s['engine']} engine, {plural(int(s['mc']), 'run')} × "
            f"{plural(int(s['steps']), 'tick')} in {float(s['wall_s']):.3f} s "
            f"(seed {s['seed']}) -> {out_dir}")


def _number(v: object, fmt: str = "{:.4g}") -> str:
    return "—" if not isinstance(v, int | float) else fmt.format(v)


def summary_table(s: Mapping[str, Any]) -> Table:
    """The summary as a two-column table: identification per segment, errors, costs and, for
    a distributed run, the loop (missed ticks, latency, faults, restarts)."""
    t = Table(show_header=False, box=None, padding=(0, 1))
    t.add_column(style="bold", no_wrap=True)
    t.add_column()
    grid_over_c = len({h.get("C") for h in s.get("hypotheses", [])}) > 1
    for seg in s.get("segments", []):
        c = f", C = {seg['C_true']:g}" if grid_over_c else ""
        bank_s = s.get("bank")
        tol = bank_s.get("tolerance", 0.15) if isinstance(bank_s, Mapping) else 0.15
        near = f"slots within {float(tol):.0%}"
        who = seg["true_id"] if seg["true_id"] is not None else near
        theta = seg.get("theta_true")
        truth = (", ".join(f"{k} = {v:g}" for k, v in theta.items()) if isinstance(theta, Mapping)
                 else f"J = {seg['J_true']:g}{c}")
        t.add_row(f"from {seg['t_start_s']:g} s: {truth} ({who})", identification(seg))
    model = s.get("model")
    u_unit = "V"  # the paper's
    if isinstance(model, Mapping):  # a model other than the paper's: its reference state
        unit = dict(zip(model["states"], model["units"], strict=True))[model["reference"]]
        t.add_row(f"{model['reference']} MSE (eq. 10), ({unit})²",
                  _number(model.get("reference_estimate_mse")))
        u_unit = str(model.get("control_unit", ""))
    else:
        t.add_row("heading MSE (eq. 10), deg²", _number(s.get("heading_estimate_mse_deg2")))
    t.add_row(f"rms(u − u_known_J){f', {u_unit}' if u_unit else ''}",
              _number(s.get("control_rms_error_vs_known_J_V")))
    cost = s.get("cost")
    if isinstance(cost, Mapping) and cost:
        parts = [f"{k} {v['mean']:.4g}" for k, v in cost.items() if isinstance(v, Mapping)]
        ratio = cost.get("adaptive_over_known_J")
        if isinstance(ratio, float):
            parts.append(f"adaptive/known_J {ratio:.4f}")
        t.add_row("eq. (4) cost, mean over runs", ", ".join(parts))
    bank = s.get("bank")
    if isinstance(bank, Mapping):
        _bank_rows(t, bank)
    skipped = s.get("ticks_without_control")
    if skipped:
        t.add_row("ticks without a control", str(skipped))
    loop = s.get("loop")
    if isinstance(loop, Mapping):
        t.add_row("loop", f"{plural(int(loop['ticks']), 'tick')} ({loop['mode']})")
        t.add_row("missed control ticks", str(loop["missed_ticks"]))
        t.add_row("fallback ticks", str(loop["fallback_ticks"]))
        lat = loop.get("latency_s") or {}
        if lat:
            t.add_row("latency z(k) → u(k)", " / ".join(
                f"{q} {1e3 * v:.2f} ms" for q, v in lat.items() if isinstance(v, float)))
        for f in loop.get("faults", []):
            t.add_row("fault", f"{f['action']} {f['target']} (pid {f['pid']}) at tick "
                               f"{f['tick']}")
        restarts = {k: v for k, v in (loop.get("restarts") or {}).items() if v}
        t.add_row("restarts", ", ".join(f"{k} ×{v}" for k, v in restarts.items()) or "none")
    return t


#: Moves the summary prints of a moving bank (the first ones decided).
MOVES_SHOWN = 6


def _slot_theta(slot: Mapping[str, Any]) -> str:
    """A move's slot's θ: ``J 2560`` for the paper's, every parameter for another model's."""
    theta = slot.get("theta")
    if isinstance(theta, Mapping):
        return ", ".join(f"{p} {float(v):.4g}" for p, v in theta.items())
    return f"J {slot['J']:.4g}"


def _bank_rows(t: Table, bank: Mapping[str, Any]) -> None:
    """A moving bank (docs/moving-bank.md): its first moves and the costs from identification
    on, moving against the fixed bank."""
    moves = bank.get("moves", [])
    t.add_row("bank moves", f"{bank.get('moves_total', len(moves))} over all runs")
    for m in moves[:MOVES_SHOWN]:
        a, r = m["added"], m["retired"]
        t.add_row(f"  run {m['run']}, {m['t_s']:g} s", f"{m['kind']}: slot {m['index']} "
                  f"{r['id']} ({_slot_theta(r)}) → {a['id']} ({_slot_theta(a)})")
    if len(moves) > MOVES_SHOWN:
        t.add_row("", f"… {len(moves) - MOVES_SHOWN} more in summary.json")
    window = bank.get("cost_after_identification")
    if isinstance(window, Mapping) and window.get("t_from_s") is not None:
        ratios = [f"{name} {window[f'{name}_over_known_J']:.4f}"
                  for name in ("adaptive", "fixed_bank") if f"{name}_over_known_J" in window]
        t.add_row(f"cost from {window['t_from_s']:g} s / known_J",
                  "moving " + ", fixed bank ".join(r.split(" ", 1)[1] for r in ratios))


def print_summary(s: Mapping[str, Any], out_dir: str, console: Console | None = None) -> None:
    """The headline (on one line, whatever the width) and :func:`summary_table`."""
    console = console if console is not None else Console()
    console.print(headline(s, out_dir), soft_wrap=True, highlight=False, markup=False)
    console.print(summary_table(s))
