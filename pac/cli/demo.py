"""The main job, on the embedded default: Simulation II as a real distributed loop.

A plant, one worker process per hypothesis J0·{1,2,3,4}, a spare worker and two fusion replicas
run over a Zenoh mesh on loopback, in accelerated real time. At 30 s the vehicle's moment of
inertia becomes 4·J0 and the bank follows it; at 40 s the demo kills the worker of the
now-true model (j4) with SIGKILL: fusion renormalizes over the three left, the ready spare
takes the id j4 (a fresh restart with --spares 0), hands off from the fused state, re-enters
at the probability floor and wins the posterior back. A live view follows the loop (plain
log lines when stdout is not a terminal); at the end the run's summary, a table of what the
demo promises with the number measured for each (and which did not hold), and the paper's
figures 7-11 under --out.

examples:
  pac demo                      # = make demo
  pac demo --speed 8 --out out/demo-fast
  pac monitor                   # from a second terminal, while it runs
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from pac import runtime
from pac.cli.monitor import format_line, render
from pac.cli.run import add_run_arguments, config_from_args
from pac.cli.summary import plural, print_summary
from pac.core import Array, BoolArray
from pac.deploy.run import DistributedRun, Fault, RunConfig
from pac.observe.telemetry import Observer

#: Early enough that the true model, back at the floor, wins the posterior back before the end
#: of Simulation II (90 s): it is the true model from 30 s and ≥ 0.9 a few seconds later.
DEFAULT_FAULT = "worker-j4:kill@40"
#: The run's options the demo does not take: its bank is the scenario's, all inside.
SKIPPED = ("hypotheses_per_worker", "external")
#: The claims' bounds (README, "What you get"; tests/system/test_distributed.py measures them).
LEAVE_WITHIN_TICKS = 2
SPARE_BACK_WITHIN_S = 1.0
WON_BACK = 0.9


def add_arguments(p: argparse.ArgumentParser) -> None:
    out = runtime.option_of(RunConfig, "out")
    p.add_argument("--out", metavar=out.metavar, default="out/demo",
                   help=f"{out.help} (default %(default)s)")
    p.add_argument("--plain", action="store_true",
                   help="log lines instead of the live view (the default when stdout is not a "
                        "terminal)")
    p.add_argument("--no-fault", action="store_true", help=f"skip the default {DEFAULT_FAULT}")
    add_run_arguments(p, defaults={"scenario": "sim2", "speed": 4.0}, skip=SKIPPED)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("WARNING", "demo")
    if not args.faults and not args.no_fault:
        args.faults = [Fault.parse(DEFAULT_FAULT)]
    cfg = config_from_args(args, args.out)
    console = Console()
    plain = args.plain or not sys.stdout.isatty()
    spares = 0 if cfg.secure is not None else cfg.spares
    faults = ", ".join(f"{f.action} {f.target} at {f.at_s:g} s" for f in cfg.faults) or "none"
    console.print(f"[bold]pac demo[/]: {cfg.scenario.name}, {len(cfg.scenario.hypotheses)} "
                  f"workers + {plural(spares, 'spare')} + {cfg.fusion} fusion replicas + plant, "
                  f"{'lockstep' if cfg.lockstep else f'real time x{cfg.speed:g}'}, faults: "
                  f"{faults} — watch from another terminal with `pac monitor --connect "
                  f"{cfg.endpoint}`")
    stop = runtime.stop_on_signals()
    with DistributedRun(cfg) as dr:
        assert dr.bus is not None
        with Observer(dr.bus, cfg.vehicle, run=cfg.run_id, u_max=cfg.scenario.u_max,
                      model=cfg.scenario.model) as obs:
            last = [0.0]

            def show(live: Live | None) -> None:
                obs.pump(0.0)
                now = time.monotonic()
                if now - last[0] < (1.0 if live is None else 0.25):
                    return
                last[0] = now
                if live is None:
                    console.print(format_line(obs.view, where=cfg.endpoint), highlight=False,
                                  markup=False, soft_wrap=True)
                else:
                    live.update(render(obs.view, title="pac demo", where=cfg.endpoint))

            if plain:
                dr.on_tick = lambda k: show(None)
                code = dr.wait(stop=stop)
            else:
                with Live(render(obs.view, title="pac demo", where=cfg.endpoint), console=console,
                          refresh_per_second=4, transient=False) as live:
                    dr.on_tick = lambda k: show(live)
                    code = dr.wait(stop=stop)
        if code != 0:
            console.print(f"[red]the plant exited with code {code}; logs in {dr.log_dir}")
            return 1
    sim = dr.result()
    print_summary(sim.summary, args.out, console)
    claims = fault_claims(sim.arrays, sim.summary, spares=spares)
    console.print(claims_table(claims))
    console.print(verdict(claims, sim.summary), highlight=False)
    from pac.engine.figures import write_figures

    paths = write_figures(sim.arrays, sim.summary, args.out)
    console.print(f"figures: {', '.join(str(p) for p in paths)}")
    console.print(f"outputs: {Path(args.out) / 'summary.json'}, {Path(args.out) / 'runs.npz'}")
    return 0


# ---------------------------------------------------------------------------------------------
# what the demo promises, measured on the run's outputs (docs/architecture.md §6)


@dataclass(frozen=True)
class Claim:
    """One promise of the demo, the number measured for it and whether it held."""

    claim: str
    measured: str
    held: bool


def _first(mask: BoolArray, start: int) -> int | None:
    """The first index ``>= start`` where ``mask`` is True, or None."""
    hits = np.flatnonzero(mask[start:])
    return None if hits.size == 0 else start + int(hits[0])


def kill_tick(published: Array, sent: float) -> int:
    """The tick in flight when the signal was sent: the last one published before it."""
    return max(0, int(np.searchsorted(published, sent)) - 1)


def true_id_at(summary: Mapping[str, Any], t: float) -> str | None:
    """The true hypothesis of the segment in force at time ``t``."""
    current = None
    for seg in summary.get("segments", []):
        if seg["t_start_s"] <= t + 1e-9:
            current = seg["true_id"]
    return current


def fault_claims(arrays: Mapping[str, NDArray[Any]], summary: Mapping[str, Any], *,
                 spares: int) -> list[Claim]:
    """The demo's claims on a finished distributed run: no control tick missed and, for the
    first worker killed (``kill``, so it is to come back): it leaves the posterior within
    :data:`LEAVE_WITHIN_TICKS`, it is back (within :data:`SPARE_BACK_WITHIN_S` of wall time
    when a spare is ready), and the true model is ≥ :data:`WON_BACK` again before the end.

    ``arrays`` as written by ``pac run``: ``t (S,)``, ``alive (S, H)``, ``posterior (1, S,
    H)``, ``published_monotonic (S,)``; ``summary`` its ``summary.json`` (``loop.faults``
    with each signal's ``sent_monotonic``)."""
    loop = summary["loop"]
    missed, ticks = int(loop["missed_ticks"]), int(loop["ticks"])
    claims = [Claim("no control tick missed", f"{missed} missed of {plural(ticks, 'tick')}",
                    missed == 0)]
    ids = [h["id"] for h in summary["hypotheses"]]
    kills = [f for f in loop.get("faults", []) if f["action"] == "kill"
             and f["target"].startswith("worker-") and f["target"][len("worker-"):] in ids]
    if not kills:
        return claims
    fault = kills[0]
    wid = fault["target"][len("worker-"):]
    i = ids.index(wid)
    t, alive, post = arrays["t"], arrays["alive"][:, i], arrays["posterior"][0]
    published = arrays["published_monotonic"]
    k_kill = kill_tick(published, float(fault["sent_monotonic"]))
    dt = float(summary["dt_s"])

    leaves = f"{wid} leaves the posterior within {LEAVE_WITHIN_TICKS} ticks"
    if spares > 0:
        returns = f"a ready spare takes the id {wid}: back within {SPARE_BACK_WITHIN_S:g} s"
    else:
        returns = f"restarted afresh, {wid} is back before the end"
    left = _first(~alive, k_kill)
    back: int | None
    if left is None:  # a spare reported in its name before fusion's deadline
        back = k_kill
        claims.append(Claim(leaves, "never left: its reports went on", True))
        claims.append(Claim(returns, "never out of the posterior", True))
    else:
        n = left - k_kill
        claims.append(Claim(leaves, f"excluded after {plural(n, 'tick')}",
                            n <= LEAVE_WITHIN_TICKS))
        back = _first(alive, left)
        if back is None:
            claims.append(Claim(returns, "never back", False))
        else:
            wall = float(published[back]) - float(fault["sent_monotonic"])
            claims.append(Claim(
                returns, f"back after {wall:.2f} s ({plural(back - k_kill, 'tick')}, "
                         f"{(back - k_kill) * dt:.1f} s of simulated time)",
                wall <= SPARE_BACK_WITHIN_S or spares == 0))

    true_id = true_id_at(summary, float(t[k_kill]))
    if true_id is not None:
        j = ids.index(true_id)
        whose = "it wins the posterior back" if true_id == wid else f"the true model {true_id}"
        text = f"{whose}: ≥ {WON_BACK:g} again before the end"
        won = None if back is None else _first(post[:, j] >= WON_BACK, back)
        if won is None:
            end = post[np.isfinite(post[:, j]), j]
            last = f"; {float(end[-1]):.3f} at the end" if end.size else ""
            claims.append(Claim(text, f"never reached {WON_BACK:g} again{last}", False))
        else:
            claims.append(Claim(text, f"at t = {float(t[won]):.1f} s, "
                                      f"{float(t[won] - t[k_kill]):.1f} s after the kill",
                                True))
    return claims


def claims_table(claims: Sequence[Claim]) -> Table:
    """The claims, what was measured and whether each held."""
    t = Table(title="what the demo promises, measured", title_justify="left")
    t.add_column("claim")
    t.add_column("measured")
    t.add_column("held", no_wrap=True)
    for c in claims:
        t.add_row(c.claim, c.measured,
                  Text("yes", style="green") if c.held else Text("NO", style="bold red"))
    return t


def verdict(claims: Sequence[Claim], summary: Mapping[str, Any]) -> str:
    """One sentence: every claim held, or which did not (and, for missed ticks, why a busy
    machine misses them)."""
    failed = [c for c in claims if not c.held]
    if not failed:
        return f"every claim held ({len(claims)} of {len(claims)})."
    lines = [f"{plural(len(failed), 'claim')} of {len(claims)} did not hold: "
             + "; ".join(f"{c.claim} ({c.measured})" for c in failed) + "."]
    loop = summary.get("loop") or {}
    if any(c.claim == "no control tick missed" for c in failed) and "plant_deadline_s" in loop:
        lines.append(f"A tick is missed when no control reaches the plant within its deadline "
                     f"({1e3 * float(loop['plant_deadline_s']):.1f} ms here, {loop['mode']}): "
                     f"on a busy machine try a lower --speed.")
    return "\n".join(lines)
