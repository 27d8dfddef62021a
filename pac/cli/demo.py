"""The main job, on the embedded default: Simulation II as a real distributed loop.

A plant, one worker process per hypothesis J0·{1,2,3,4} and two fusion replicas run over a
Zenoh mesh on loopback, in accelerated real time. At 30 s the vehicle's moment of inertia
becomes 4·J0 and the bank follows it; at 50 s the demo kills the worker of the now-true
model (j4) with SIGKILL: fusion renormalizes over the three left, the supervisor restarts
the worker, it hands off from the fused state, re-enters at the probability floor and wins
the posterior back. A live view follows the loop (plain log lines when stdout is not a
terminal); at the end a summary table and the paper's figures 7-11 under --out.

examples:
  pac demo                      # = make demo
  pac demo --speed 8 --out out/demo-fast
  pac monitor                   # from a second terminal, while it runs
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from pac import runtime
from pac.cli.monitor import format_line, render
from pac.cli.run import add_run_arguments, config_from_args
from pac.deploy.run import DistributedRun, Fault
from pac.observe.telemetry import Observer

DEFAULT_FAULT = "worker-j4:kill@50"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default="sim2",
                   help="built-in name or TOML path (default sim2)")
    p.add_argument("--out", metavar="DIR", default="out/demo",
                   help="output directory (default %(default)s)")
    p.add_argument("--plain", action="store_true", help="log lines instead of the live view")
    p.add_argument("--no-fault", action="store_true", help=f"skip the default {DEFAULT_FAULT}")
    add_run_arguments(p, default_speed=4.0)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging("WARNING", "demo")
    if not args.fault and not args.no_fault:
        args.fault = [Fault.parse(DEFAULT_FAULT)]
    cfg = config_from_args(args, args.out)
    console = Console()
    plain = args.plain or not sys.stdout.isatty()
    console.print(f"[bold]pac demo[/]: {cfg.scenario.name}, {len(cfg.scenario.hypotheses)} "
                  f"workers + {cfg.fusion} fusion replicas + plant, "
                  f"{'lockstep' if cfg.lockstep else f'real time x{cfg.speed:g}'}, faults: "
                  f"{', '.join(f'{f.action} {f.target} at {f.at_s:g} s' for f in cfg.faults)}"
                  f" — watch from another terminal with `pac monitor --connect {cfg.endpoint}`")
    stop = runtime.stop_on_signals()
    with DistributedRun(cfg) as dr:
        assert dr.bus is not None
        with Observer(dr.bus, cfg.vehicle, run=cfg.run_id) as obs:
            last = [0.0]

            def show(live: Live | None) -> None:
                obs.pump(0.0)
                now = time.monotonic()
                if now - last[0] < (1.0 if live is None else 0.25):
                    return
                last[0] = now
                if live is None:
                    console.print(format_line(obs.view), highlight=False, markup=False,
                                  soft_wrap=True)
                else:
                    live.update(render(obs.view, title="pac demo"))

            if plain:
                dr.on_tick = lambda k: show(None)
                code = dr.wait(stop=stop)
            else:
                with Live(render(obs.view, title="pac demo"), console=console,
                          refresh_per_second=4, transient=False) as live:
                    dr.on_tick = lambda k: show(live)
                    code = dr.wait(stop=stop)
        if code != 0:
            console.print(f"[red]the plant exited with code {code}; logs in {dr.log_dir}")
            return 1
    sim = dr.result()
    console.print(summary_table(sim.summary))
    from pac.engine.figures import write_figures

    paths = write_figures(sim.arrays, sim.summary, args.out)
    console.print(f"figures: {', '.join(str(p) for p in paths)}")
    console.print(f"outputs: {Path(args.out) / 'summary.json'}, {Path(args.out) / 'runs.npz'}")
    return 0


def summary_table(s: dict[str, object]) -> Table:
    loop = s["loop"]
    assert isinstance(loop, dict)
    t = Table(title=f"{s['scenario']}: distributed run", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    t.add_row("ticks", f"{loop['ticks']} ({loop['mode']})")
    t.add_row("missed control ticks", str(loop["missed_ticks"]))
    t.add_row("fallback ticks", str(loop["fallback_ticks"]))
    lat = loop.get("latency_s") or {}
    if lat:
        t.add_row("latency z(k) -> u(k)", " / ".join(
            f"{q} {1e3 * v:.2f} ms" for q, v in lat.items()))
    for f in loop.get("faults", []):
        t.add_row("fault", f"{f['action']} {f['target']} (pid {f['pid']}) at tick {f['tick']}")
    restarts = {k: v for k, v in loop.get("restarts", {}).items() if v}
    t.add_row("restarts", ", ".join(f"{k} x{v}" for k, v in restarts.items()) or "none")
    for seg in s["segments"]:  # type: ignore[attr-defined]
        def fmt(v: object) -> str:
            return "never" if v is None else f"{v:.1f} s"

        t.add_row(f"J = {seg['J_true']:g} from {seg['t_start_s']:g} s",
                  f"{seg['true_id']} largest after {fmt(seg['time_to_largest_s'])}, "
                  f">= 0.9 after {fmt(seg['time_to_p90_s'])}")
    cost = s.get("cost")
    if isinstance(cost, dict) and "adaptive" in cost:
        t.add_row("eq. (4) cost", f"{cost['adaptive']['mean']:.4g}")
    t.add_row("rms(u - u_desired)", f"{s['control_rms_error_vs_known_J_V']:.4g}")
    return t

