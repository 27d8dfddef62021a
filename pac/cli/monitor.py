"""Watch a running loop live: tick and time, the reference state (the paper's heading) vs.
its command, the applied control, the posterior of every hypothesis (with its θ), which
workers and fusion replicas are alive or missing (and for how long one has been gone),
restarts per process, missed ticks, rejected payloads, implausible reports, quarantined
workers and re-adoptions per replica, conflicting controls, ticks on which replicas
disagreed, and the tick rate. When the bank moves (docs/protocol.md §6.9) it shows the bank's
slots (id, J, C, posterior) in slot order, the retired hypotheses, and the last moves. Before
the first measurement it says it is waiting for a loop at the endpoint; once the plant and
every other process of the loop have gone after the last tick, that the run finished. With
--scenario it names the states and parameters as the scenario's model does, with their units
(default: the paper's heading, J and C), and knows its actuator limit.

It joins the loop as a zenoh client of the run's hub (default: connect to tcp/127.0.0.1:7447;
with --listen, as a peer), only subscribes,
and holds the liveliness token pac/<vehicle>/alive/monitor/monitor-<pid> (with --secure:
.../monitor/<identity>). On a terminal it draws a live view; when stdout is not a terminal (or
with --plain) it prints one plain line per second instead. Ctrl-C (SIGINT) or SIGTERM ends it
cleanly.

examples:
  pac monitor
  pac monitor --connect tcp/10.231.0.1:7447 --vehicle auv0
  pac monitor --plain --duration 10 > loop.log
  pac monitor --scenario examples/dc_motor/dc_motor.toml
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO

from rich.console import Console, Group, JustifyMethod, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from pac import runtime, wire
from pac.bus import Bus, BusConfig, ZenohBus, open_when_answered
from pac.core import scenario as scenario_mod
from pac.observe.telemetry import FINISHED, WAITING, LoopView, Observer, move_text, theta_text
from pac.runtime import option, positive_float

log = logging.getLogger("pac.monitor")

SPARK_CHARS = "▁▂▃▄▅▆▇█"
BAR_WIDTH = 30
SPARK_WIDTH = 60
#: Redraws per second of the live view when --refresh is not given.
REFRESH_HZ = 4.0
MOVES_SHOWN = 5  # the last moves of a moving bank in the live view
_EIGHTHS = " ▏▎▍▌▋▊▉"


@dataclass(frozen=True)
class MonitorConfig:
    """``pac monitor``: which loop, how to show it, for how long; each field a command line
    gives with its ``pac monitor`` option (:func:`pac.runtime.option`), the others from the
    network's options.

    Attributes
    ----------
    vehicle : watches ``pac/<vehicle>/**``.
    bus : how to join the mesh.
    token_id : the id of its token ``alive/monitor/<token_id>``
        (:func:`pac.runtime.observer_token_id`).
    """

    vehicle: str = wire.DEFAULT_VEHICLE
    bus: BusConfig = field(default_factory=BusConfig)
    token_id: str = field(default_factory=lambda: f"monitor-{os.getpid()}")
    #: None: follow the run of the latest measurement
    run: str | None = option(
        None, "only this run id (default: follow the latest measurement's run)")
    #: None: until stopped
    duration: float | None = option(
        None, "exit after this many seconds (default: until Ctrl-C)", metavar="SECONDS",
        parse=positive_float)
    #: one plain line per second instead of the live view (:func:`run` also sets it when
    #: stdout is not a terminal)
    plain: bool = option(
        False, "one plain line per second (the default when stdout is not a terminal)")
    #: for its model's names and units and its actuator limit (None: the paper's model, the
    #: limit learned)
    scenario: str | None = option(
        None, "the loop's scenario (built-in name or TOML path), for its model's states, "
              "parameters and units and its actuator limit", metavar="SCENARIO")
    refresh_hz: float = option(
        REFRESH_HZ, f"redraws per second of the live view (default {REFRESH_HZ})",
        flag="--refresh", metavar="HZ", parse=positive_float)


# ---------------------------------------------------------------------------------------------
# drawing


def sparkline(values: Sequence[float], lo: float | None = None, hi: float | None = None,
              width: int = SPARK_WIDTH) -> str:
    """The last ``width`` values as block characters scaled to [lo, hi] (default: their
    range); NaN is a blank."""
    vals = list(values)[-width:]
    finite = [v for v in vals if math.isfinite(v)]
    if not finite:
        return " " * len(vals)
    lo = min(finite) if lo is None else lo
    hi = max(finite) if hi is None else hi
    span = hi - lo
    out = []
    for v in vals:
        if not math.isfinite(v):
            out.append(" ")
        elif span <= 0:
            out.append(SPARK_CHARS[len(SPARK_CHARS) // 2])
        else:
            i = int((min(max(v, lo), hi) - lo) / span * (len(SPARK_CHARS) - 1) + 0.5)
            out.append(SPARK_CHARS[i])
    return "".join(out)


def bar(fraction: float, width: int = BAR_WIDTH) -> str:
    """A horizontal bar of ``fraction`` (clipped to [0, 1]) of ``width`` cells, in eighths."""
    f = min(max(fraction, 0.0), 1.0) if math.isfinite(fraction) else 0.0
    eighths = round(f * width * 8)
    full, part = divmod(eighths, 8)
    text = "█" * full + (_EIGHTHS[part] if part else "")
    return text.ljust(width)


def unit_suffix(unit: str) -> str:
    """How a value's unit follows it: ``°`` for degrees (the paper's heading), else a space
    and the unit (none for no unit)."""
    return "°" if unit == "deg" else f" {unit}" if unit else ""


def _scale(heading: float | None, cmd: float | None, width: int = 41, unit: str = "°"
           ) -> Text:
    """A symmetric scale with 0 in the middle, the command (▼) and the reference state (●)
    (the paper's heading), in ``unit`` (:func:`unit_suffix`)."""
    vals = [abs(v) for v in (heading, cmd) if v is not None and math.isfinite(v)]
    half = max([*vals, 1.0]) * 1.25
    cells = ["─"] * width
    cells[width // 2] = "┼"

    def pos(v: float) -> int:
        return round((v + half) / (2 * half) * (width - 1))

    out = Text()
    marks: dict[int, tuple[str, str]] = {}
    if cmd is not None and math.isfinite(cmd):
        marks[pos(cmd)] = ("▼", "bold yellow")
    if heading is not None and math.isfinite(heading):
        marks[pos(heading)] = ("●", "bold cyan")
    out.append(f"{-half:+7.1f}{unit} ", style="dim")
    for i, c in enumerate(cells):
        ch, style = marks.get(i, (c, "dim"))
        out.append(ch, style=style)
    out.append(f" {half:+.1f}{unit}", style="dim")
    return out


def _num(v: float | None, fmt: str = "{:+.3f}", none: str = "—") -> str:
    return none if v is None or not math.isfinite(v) else fmt.format(v)


def token_state(view: LoopView, role: str, ident: str, now: float | None = None) -> str:
    """``up``, ``gone 4.2 s`` (since its token vanished), ``gone`` (never seen) or, once the
    run finished, ``ended``; a worker a moving bank retired is ``retiring`` while its token
    is up, then ``retired``."""
    retired = role == wire.ROLE_WORKER and view.is_retired(ident)
    if view.is_alive(role, ident):
        return "retiring" if retired else "up"
    if retired:
        return "retired"
    if view.state() == FINISHED:
        return "ended"
    gone = view.gone_for(role, ident, now)
    return "gone" if gone is None else f"gone {gone:.1f} s"


def _dot(view: LoopView, role: str, ident: str, now: float | None = None) -> Text:
    state = token_state(view, role, ident, now)
    if state == "up":
        return Text("● up", style="green")
    if state == "retiring":
        return Text("● retiring", style="yellow")
    return Text(f"○ {state}", style="dim" if state in ("ended", "retired") else "red")


def _restarts(view: LoopView, role: str, ident: str) -> Text:
    n = view.restarts_of(role, ident)
    return Text(str(n), style="bold yellow" if n else "")


def waiting_text(where: str | None) -> str:
    """What the monitor says until the first measurement arrives."""
    return f"waiting for a loop at {where or 'the mesh'} … (no measurement yet)"


def render(view: LoopView, now: float | None = None, *, title: str | None = None,
           where: str | None = None) -> RenderableType:
    """The live view of ``view`` as one rich renderable (a panel): what ``pac monitor`` draws,
    reusable by any command holding its own :class:`~pac.observe.telemetry.Observer`;
    ``where`` names the endpoint it is attached to (for the waiting message)."""
    if view.state() == WAITING:
        return Panel(Text(waiting_text(where), style="bold yellow"),
                     title=title or "pac monitor", title_align="left", border_style="blue")
    head = Text()
    head.append(f"vehicle {view.vehicle}", style="bold")
    head.append(f"  run {view.run or '—'}")
    head.append(f"  tick {view.tick if view.tick is not None else '—'}", style="bold")
    head.append(f"  t {_num(view.t, '{:.2f} s')}")
    head.append(f"  {view.ticks_per_s(now):.1f} ticks/s")
    head.append("  plant ")
    head.append_text(_dot(view, wire.ROLE_PLANT, "plant", now))
    if view.restarts_of(wire.ROLE_PLANT, "plant"):
        head.append(f" (restarts {view.restarts_of(wire.ROLE_PLANT, 'plant')})", style="yellow")
    if view.state() == FINISHED:
        head.append("  run finished", style="bold yellow")

    rows = list(view.history)
    headings = [r.heading if math.isfinite(r.heading) else r.z for r in rows]
    cmds = [r.psi_cmd for r in rows]
    finite = [v for v in (*headings, *cmds) if math.isfinite(v)]
    lo, hi = (min(finite), max(finite)) if finite else (None, None)
    err = (view.heading - view.psi_cmd if view.heading is not None
           and view.psi_cmd is not None else None)
    loop = Table.grid(padding=(0, 2))
    loop.add_column(style="bold", no_wrap=True)
    loop.add_column(no_wrap=True)
    fam = view.model
    unit = unit_suffix(fam.state_units[fam.reference_index])
    z_unit = unit_suffix(fam.output_units[0])  # z: the first output
    true_theta = "  ".join(f"{p} {v:g}" for p, v in view.theta_true.items())
    loop.add_row(fam.reference, Text.assemble(
        (f"{_num(view.heading, '{:+8.2f}' + unit)}", "bold cyan"), "  command ",
        (f"{_num(view.psi_cmd, '{:+.2f}' + unit)}", "bold yellow"),
        f"  error {_num(err, '{:+.2f}' + unit)}  z {_num(view.z, '{:+.2f}' + z_unit)}",
        f"  true {true_theta or '—'}"))
    loop.add_row("", _scale(view.heading, view.psi_cmd, unit=unit))
    loop.add_row("history", Text(sparkline(headings, lo, hi), style="cyan"))
    loop.add_row("command", Text(sparkline(cmds, lo, hi), style="yellow"))
    loop.add_row("control u", Text.assemble(
        (_num(view.u, "{:+.5f}" + unit_suffix(fam.control_unit)), "bold"),
        f"  (tick {view.u_tick if view.u_tick is not None else '—'})"))
    loop.add_row("", Text(sparkline([r.u for r in rows]), style="magenta"))

    bank = view.bank
    hyp_title = ("hypotheses" if bank is None else
                 f"moving bank (tick {bank.k} on, {view.moves_total} moves)")
    hyp = Table(title=hyp_title, title_justify="left", expand=False, box=None, padding=(0, 1))
    params = view.parameter_names()
    units = dict(zip(fam.parameters, fam.parameter_units, strict=True))
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        *((("slot", "right"),) if bank is not None else ()),
        ("id", "left"), *((f"{p} [{units[p]}]" if units.get(p) else p, "right")
                          for p in params), ("worker", "left"),
        ("restarts", "right"), ("posterior", "left"), ("p", "right"), ("report", "right"))
    for name, justify in columns:
        hyp.add_column(Text(name), justify=justify, no_wrap=True)  # a unit is no markup
    order = view.hypothesis_order()
    slot = {} if bank is None else {s.id: i for i, s in enumerate(bank.slots)}
    known = [h.posterior for h in order if h.posterior is not None]
    best = max(known) if known else None
    for h in order:
        p = h.posterior
        style = "bold green" if p is not None and p == best else "blue"
        index = slot.get(h.wid)
        hyp.add_row(*(() if bank is None else ("—" if index is None else str(index),)),
                    h.wid, *(_num(h.theta.get(p), "{:g}") for p in params),
                    _dot(view, wire.ROLE_WORKER, h.wid, now),
                    _restarts(view, wire.ROLE_WORKER, h.wid),
                    Text(bar(p if p is not None else 0.0), style=style),
                    _num(p, "{:.4f}"), str(h.report_k) if h.report_k is not None else "—",
                    style="dim" if h.retired_k is not None else None)
    moves = Text()
    for m in list(view.moves)[-MOVES_SHOWN:]:
        moves.append(f"  {move_text(m)}\n", style="yellow")

    fus = Table(title="fusion replicas", title_justify="left", box=None, padding=(0, 1))
    for name in ("id", "token", "restarts", "tick", "u", "fused", "missing", "fallback",
                 "rejected", "implausible", "quarantined", "re-adopted"):
        fus.add_column(name, no_wrap=True)
    fids = sorted(set(view.replicas) | set(view.alive_ids(wire.ROLE_FUSION)))
    for fid in fids:
        rep = view.replicas.get(fid)
        token = _dot(view, wire.ROLE_FUSION, fid, now)
        restarts = _restarts(view, wire.ROLE_FUSION, fid)
        if rep is None:
            fus.add_row(fid, token, restarts, "—", "—", "—", "—", "—", "—", "—", "—", "—")
            continue
        fus.add_row(fid, token, restarts, str(rep.k),
                    _num(rep.u, "{:+.5f}"), ",".join(rep.alive) or "—",
                    Text(",".join(rep.missing) or "—",
                         style="red" if rep.missing else ""),
                    Text("YES" if rep.fallback else "no",
                         style="bold red" if rep.fallback else ""),
                    str(rep.rejected_total),
                    Text(" ".join(f"{w}:{n}" for w, n in sorted(rep.implausible.items()))
                         or "—", style="red" if rep.implausible else ""),
                    Text(",".join(rep.quarantined) or "—",
                         style="bold red" if rep.quarantined else ""),
                    Text(str(rep.readopted), style="yellow" if rep.readopted else ""))

    foot = Text()
    foot.append("missed ticks ")
    foot.append(f"{view.missed_ticks}", style="bold red" if view.missed_ticks else "bold")
    foot.append(f"/{view.judged_ticks}")
    if view.conflicts:
        foot.append(f"   conflicts {view.conflicts}", style="bold red")
    if view.disagreements:
        foot.append(f"   disagreements {view.disagreements}", style="bold red")
    foot.append("   rejected payloads ")
    foot.append(f"{view.rejected_total}", style="bold red" if view.rejected_total else "bold")
    by_kind = view.rejected_by_kind()
    if by_kind:
        foot.append(" (" + ", ".join(f"{k} {n}" for k, n in by_kind.items()) + ")")
    in_bank = view.bank_ids()
    workers = [w for w in view.alive_ids(wire.ROLE_WORKER) if w in in_bank]
    foot.append(f"   workers {len(workers)}/{len(in_bank)}")
    observers = {r: len(view.alive_ids(r)) for r in (wire.ROLE_MONITOR, wire.ROLE_RECORDER)}
    foot.append("   observers " + ", ".join(f"{r} {n}" for r, n in observers.items()))
    if view.dropped:
        foot.append(f"   dropped {view.dropped}", style="red")
    if view.operator_psi_cmd is not None:
        foot.append(f"   operator command {view.operator_psi_cmd:+.2f}°")

    parts: list[RenderableType] = [head, Text(), loop, Text(), hyp, Text()]
    if view.moves:
        parts += [Text("last moves", style="bold"), moves]
    body = Group(*parts, fus, Text(), foot)
    return Panel(body, title=title or "pac monitor", title_align="left", border_style="blue")


def format_line(view: LoopView, now: float | None = None, *, where: str | None = None) -> str:
    """One plain log line of the view (``pac monitor --plain``)."""
    if view.state() == WAITING:
        return waiting_text(where)
    in_bank = view.bank_ids()
    post = " ".join(f"{h.wid}:{_num(h.posterior, '{:.3f}')}" for h in view.hypothesis_order()
                    if h.retired_k is None)
    workers = [w for w in view.alive_ids(wire.ROLE_WORKER) if w in in_bank]
    fusion = ",".join(view.alive_ids(wire.ROLE_FUSION)) or "-"
    fallback = ",".join(fid for fid, r in sorted(view.replicas.items()) if r.fallback)
    parts = [
        f"k={view.tick if view.tick is not None else '-'}",
        f"t={_num(view.t, '{:.2f}', '-')}",
        f"{view.model.reference}={_num(view.heading, '{:.3f}', '-')}",
        f"cmd={_num(view.psi_cmd, '{:.3f}', '-')}",
        f"u={_num(view.u, '{:.6g}', '-')}",
        f"posterior=[{post}]",
        f"workers={len(workers)}/{len(in_bank)}",
        f"fusion={fusion}",
        f"plant={token_state(view, wire.ROLE_PLANT, 'plant', now).replace(' ', '')}",
        f"missed={view.missed_ticks}",
        f"rejected={view.rejected_total}",
        f"rate={view.ticks_per_s(now):.1f}/s",
    ]
    if fallback:
        parts.append(f"fallback={fallback}")
    lies = {w: n for r in view.replicas.values() for w, n in r.implausible.items()}
    if lies:
        parts.append("implausible=" + ",".join(f"{w}:{n}" for w, n in sorted(lies.items())))
    quarantined = sorted({w for r in view.replicas.values() for w in r.quarantined})
    if quarantined:
        parts.append("quarantined=" + ",".join(quarantined))
    if view.conflicts:
        parts.append(f"conflicts={view.conflicts}")
    if view.disagreements:
        parts.append(f"disagreements={view.disagreements}")
    readopted = {fid: r.readopted for fid, r in sorted(view.replicas.items()) if r.readopted}
    if readopted:
        parts.append("readopted=" + ",".join(f"{f}:{n}" for f, n in readopted.items()))
    if view.dropped:
        parts.append(f"dropped={view.dropped}")
    if view.bank is not None:
        parts.append("bank=[" + " ".join(f"{s.id}:{theta_text(s.theta, ',')}"
                                         for s in view.bank.slots) + "]")
    retired = sorted(h.wid for h in view.hypotheses.values() if h.retired_k is not None)
    if retired:
        parts.append("retired=" + ",".join(retired))
    if view.moves:
        parts.append(f"moves={view.moves_total} last_move=[{move_text(view.moves[-1])}]")
    gone = {w: view.gone_for(wire.ROLE_WORKER, w, now) for w in sorted(view.hypotheses)
            if not view.is_retired(w)}
    if view.state() != FINISHED and any(s is not None for s in gone.values()):
        parts.append("gone=" + ",".join(f"{w}:{s:.1f}s" for w, s in gone.items()
                                        if s is not None))
    if view.restarts:
        parts.append("restarts=" + ",".join(
            f"{role}-{ident}:{n}" for (role, ident), n in sorted(view.restarts.items())))
    if view.state() == FINISHED:
        parts.append("run finished")
    return " ".join(parts)


# ---------------------------------------------------------------------------------------------
# running


def watch(observer: Observer, stop: threading.Event, *, until: float | None = None,
          plain: bool = False, console: Console | None = None, out: IO[str] | None = None,
          refresh_hz: float = REFRESH_HZ, line_every_s: float = 1.0,
          where: str | None = None) -> None:
    """Show ``observer``'s view until ``stop`` is set or ``time.monotonic()`` reaches
    ``until``: a rich live view on ``console``, or with ``plain`` one :func:`format_line`
    per ``line_every_s`` on ``out``; either way a last frame or line at the end shows
    everything received. ``where`` names the endpoint (for the waiting message). The
    observer must be started; it is pumped on this thread."""
    view = observer.view

    def done() -> bool:
        return stop.is_set() or (until is not None and time.monotonic() >= until)

    def wait_until(t: float) -> None:
        while not done() and time.monotonic() < t:
            left = t - time.monotonic()
            if until is not None:
                left = min(left, until - time.monotonic())
            observer.pump(max(0.0, min(0.1, left)))

    if plain:
        stream = out if out is not None else sys.stdout
        next_line = time.monotonic() + line_every_s
        while not done():
            wait_until(next_line)
            if done():
                break
            print(format_line(view, where=where), file=stream, flush=True)
            next_line += line_every_s
        observer.pump(0.0)
        print(format_line(view, where=where), file=stream, flush=True)
        return
    period = 1.0 / refresh_hz
    with Live(render(view, where=where), console=console, auto_refresh=False,
              transient=False) as live:
        while not done():
            wait_until(time.monotonic() + period)
            live.update(render(view, where=where), refresh=True)
        observer.pump(0.0)  # the last frame shows everything received
        live.update(render(view, where=where), refresh=True)


def main(cfg: MonitorConfig, stop: threading.Event, *,
         bus_factory: Callable[[BusConfig], Bus] = ZenohBus, console: Console | None = None,
         out: IO[str] | None = None) -> int:
    """Attach to the loop and show it until ``stop`` or ``cfg.duration``; the session is
    always closed."""
    until = None if cfg.duration is None else time.monotonic() + cfg.duration
    where = ", ".join(cfg.bus.connect or cfg.bus.listen)
    next_line = [time.monotonic()]
    shown = console or Console()  # one console for the waiting lines and the live view

    def waiting() -> bool:  # until the run's hub answers: the waiting line once a second
        now = time.monotonic()
        if now >= next_line[0]:
            if cfg.plain:
                print(waiting_text(where), file=out or sys.stdout, flush=True)
            else:
                shown.print(waiting_text(where))
            next_line[0] = now + 1.0
        return until is None or now < until

    sc = scenario_mod.load(cfg.scenario) if cfg.scenario is not None else None
    opened = open_when_answered(cfg.bus, stop, bus_factory, waiting)
    if opened is None:
        log.info("monitor stopped before the loop's hub answered")
        return 0
    with opened as bus, Observer(bus, cfg.vehicle, run=cfg.run,
                                 u_max=None if sc is None else sc.u_max,
                                 model=None if sc is None else sc.model) as obs:
        # announced after the subscriptions (declarations travel in order)
        bus.declare_token(wire.alive_key(cfg.vehicle, wire.ROLE_MONITOR, cfg.token_id))
        log.info("monitor attached: %s on %s", wire.vehicle_expr(cfg.vehicle), where)
        watch(obs, stop, until=until, plain=cfg.plain, console=shown, out=out,
              refresh_hz=cfg.refresh_hz, where=where)
    log.info("monitor detached")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_options(p, MonitorConfig, first=False)
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "monitor")
    net = runtime.network(args)
    given = runtime.read_options(args, MonitorConfig)
    given["plain"] = given["plain"] or not sys.stdout.isatty()
    cfg = MonitorConfig(vehicle=net.vehicle, bus=runtime.bus_config(net),
                        token_id=runtime.observer_token_id(net, "monitor"), **given)
    return main(cfg, runtime.stop_on_signals())
