"""The paper's figures 2-11, drawn from the arrays and summary of docs/architecture.md §6: as
:class:`~matplotlib.figure.Figure` objects (one function per plot, which a notebook shows
inline: ``pac.figures.model_selection(sim)``) or as PNG files (:func:`write_figures`).

Simulation I (one stretch of constant true J) is drawn as figures 2-6, Simulation II (J
changes) as figures 7-11; the same five plots, numbered and ordered as in the paper:

====================  =====  =====  ==================================================
plot                  sim1   sim2   content
====================  =====  =====  ==================================================
control               2      8      run 0: desired vs. adaptive u; mean over runs
control error         3      9      mean over runs of u − u_desired and its ±rms band
model selection       4      7      mean posterior of every hypothesis of J vs. time
orientation           5      10     run 0: true heading, fused estimate, command
orientation MSE       6      11     eq. (10): mean over runs of (x1 − x̂1)²
====================  =====  =====  ==================================================

Ticks without a control (a distributed run's missed ticks: NaN estimate and posterior) are
gaps in every estimate and error curve, never zeros; their means leave them out, and a legend
entry says how many ticks were left out.

Hypotheses are labelled by every parameter that varies across the bank, with its unit
(``J = 2560 lb·ft²``; ``J = 2560 lb·ft², C = 150 lb·ft²/s`` in a J × C grid); a bank of more
than :data:`LEGEND_INSIDE_MAX` gets its legend below the plot, outside the data.

Headless: figures are :class:`matplotlib.figure.Figure` objects on an Agg canvas, never
pyplot, so nothing global is touched and no display is needed; IPython and Jupyter show them
as PNG by themselves (:class:`PaperFigure`), without pyplot or ``%matplotlib inline``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from numpy.typing import NDArray

from pac import files
from pac.core import Array, BoolArray
from pac.core.scenario import UNITS
from pac.engine import outputs
from pac.engine.result import Simulation

Which = Literal["auto", "sim1", "sim2", "all"]

FIGSIZE = (8.0, 4.5)  # inches
DPI = 120

#: The paper's captions, by plot; ``{mc}`` is the number of Monte Carlo runs, ``{system}``
#: "AUV" and ``{state}`` "Orientation" for the paper's model (another model: its scenario's
#: name and its reference state).
CAPTIONS = {
    "control": "{system}: Desired vs. Adaptive Control Signals",
    "control_error": "{system}: Error between Desired and Adaptive Control Signals",
    "model_selection": "Adaptive Filter: Model Selection",
    "orientation": "{system} {state}: Actual vs. Adaptive Estimate",
    "orientation_mse": "{system} {state}: Mean Square Error over {mc} Monte Carlo Runs",
}

#: (figure number, plot) in the paper's order for each simulation.
NUMBERING: dict[str, tuple[tuple[int, str], ...]] = {
    "sim1": ((2, "control"), (3, "control_error"), (4, "model_selection"),
             (5, "orientation"), (6, "orientation_mse")),
    "sim2": ((7, "model_selection"), (8, "control"), (9, "control_error"),
             (10, "orientation"), (11, "orientation_mse")),
}

# Colours: truth/desired in near-black, the adaptive scheme in a strong red, runs' spread in
# light blue-grey; hypotheses in the tab10 cycle.
C_TRUE = "#1a1a1a"
C_ADAPT = "#d62728"
C_MEAN = "#1f77b4"
C_CMD = "#7f7f7f"
C_SEG = "#404040"

#: Most hypotheses whose legend sits inside the model-selection plot; more go below it.
LEGEND_INSIDE_MAX = 4

# Zoom on the start of a segment: from ZOOM_BEFORE s before it until the true hypothesis's mean
# posterior first reaches 0.9, plus max(ZOOM_MARGIN s, ZOOM_MARGIN_FRACTION of that time);
# ZOOM_UNIDENTIFIED s from the start when it never does.
ZOOM_BEFORE = 0.5
ZOOM_MARGIN = 1.0
ZOOM_MARGIN_FRACTION = 0.25
ZOOM_UNIDENTIFIED = 5.0


class PaperFigure(Figure):
    """A matplotlib Figure that IPython and Jupyter display as PNG (``_repr_png_``): a Figure
    made without pyplot has no display of its own."""

    def _repr_png_(self) -> bytes:
        buf = io.BytesIO()
        self.savefig(buf, format="png")
        return buf.getvalue()


@dataclass(frozen=True)
class _Data:
    """What every plot needs, taken once from the arrays and the summary."""

    arrays: dict[str, NDArray[Any]]
    t: Array
    mc: int
    segments: list[dict[str, Any]]
    hyp_labels: list[str]
    hyp_colors: list[Any]
    shown: tuple[bool, bool]  # whether labels show J, C (those that vary across the bank)
    grid_columns: int  # values of J in a J × C grid of 2 or more values of C, else 0
    meta: str
    kept: BoolArray  # (S,) the ticks that had a control (outputs.control_ticks)
    #: the reference state (the heading for the paper's model): index, name and unit, from
    #: the summary's ``model`` of another model (docs/models.md)
    reference: tuple[int, str, str] = (0, "heading", "deg")
    #: θ's parameters and their units (the paper's J and C, or the summary's ``model``)
    parameters: tuple[tuple[str, str], ...] = (("J", UNITS["J"]), ("C", UNITS["C"]))
    control_unit: str = UNITS["u"]  # the paper's V, or the summary's ``model``
    #: the captions' system and state, and what the desired control knows
    system: str = "AUV"
    state: str = "Orientation"
    known: str = "true J known"

    @property
    def u_unit(self) -> str:
        """`` (unit)`` after a control's label, nothing without a unit."""
        return f" ({self.control_unit})" if self.control_unit else ""

    @property
    def gaps(self) -> str | None:
        """What the legends say of the ticks without a control, if there are any."""
        n = int(self.kept.size - self.kept.sum())
        return f"gaps: {n} tick{'s' if n != 1 else ''} without control left out" if n else None

    def gaps_label(self, ax: Axes) -> None:
        """A legend entry for :attr:`gaps` (nothing when no tick was left out)."""
        if self.gaps:
            ax.plot([], [], " ", label=self.gaps)


def write_figures(
    arrays: dict[str, NDArray[Any]],
    summary: dict[str, Any],
    out_dir: str | Path,
    which: Which | str = "auto",
) -> list[Path]:
    """Write the paper's figures as PNG into ``out_dir`` (created if needed).

    ``which``: ``"sim1"`` → figures 2-6, ``"sim2"`` → figures 7-11, ``"all"`` → both
    numberings from the same data, ``"auto"`` → sim1 if the run has a single stretch of
    constant true J, else sim2. Returns the paths written, in figure-number order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    d = _prepare(arrays, summary)
    for name, fig in _paper_figures(d, which) + _bank_figures(d):
        path = out / name
        with files.replacing(path) as tmp:
            fig.savefig(tmp, format="png")
        paths.append(path)
    return paths


#: The file of a moving bank's figure (:func:`bank_over_time`), after the paper's.
BANK_FIGURE = "bank_over_time.png"


def _bank_figures(d: _Data) -> list[tuple[str, PaperFigure]]:
    moving = "bank_J" in d.arrays or "bank_theta" in d.arrays
    return [(BANK_FIGURE, _bank_over_time(d))] if moving else []


def bank_over_time(sim: Simulation) -> PaperFigure:
    """A moving bank (docs/moving-bank.md): run 0's slots, each one's J against t coloured by
    its posterior, with the true J drawn over them (another model's: the first parameter
    whose value differs across the slots, by its name and unit)."""
    return _bank_over_time(_prepare(sim.arrays, sim.summary))


def _bank_over_time(d: _Data) -> PaperFigure:
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig = PaperFigure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    fig.suptitle("Moving bank: hypotheses over time, run 0", fontsize=12, fontweight="bold")
    ax.set_title(d.meta, loc="right", fontsize=8, color="0.4")
    post = d.arrays["posterior"][0]  # (S, N)
    name, unit = d.parameters[0]
    if "bank_J" in d.arrays:
        bank_J, J_true = d.arrays["bank_J"][0], d.arrays.get("J_true")
    else:  # another model's θ (S, N, P): the first parameter the bank moves
        theta = d.arrays["bank_theta"][0]
        j = next((j for j in range(theta.shape[-1])
                  if np.unique(theta[..., j]).size > 1), 0)
        name, unit = d.parameters[j]
        bank_J = theta[..., j]
        truth = d.arrays.get("theta_true")
        J_true = None if truth is None else np.asarray(truth)[:, j]
    cmap, norm = colormaps["viridis"], Normalize(0.0, 1.0)
    for n in range(bank_J.shape[1]):
        ax.scatter(d.t, bank_J[:, n], c=post[:, n], cmap=cmap, norm=norm, s=6,
                   linewidths=0, zorder=3)
    if J_true is not None and np.size(J_true) == d.t.size:
        ax.plot(d.t, J_true, color=C_ADAPT, linewidth=1.4, label=f"true {name}", zorder=4)
    ax.set_yscale("log")
    _style(ax, d)
    _mark_segments(ax, d)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{name} of each slot ({unit})")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax,
                 label="posterior probability of the slot")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    return fig


def paper_figures(sim: Simulation, which: Which | str = "auto") -> dict[str, PaperFigure]:
    """The figures :func:`write_figures` writes, by file name, in figure-number order."""
    return dict(_paper_figures(_prepare(sim.arrays, sim.summary), which))


def _paper_figures(d: _Data, which: str) -> list[tuple[str, PaperFigure]]:
    sets = _numberings(which, len(d.segments))
    jobs = sorted((n, kind) for s in sets for n, kind in NUMBERING[s])
    return [(f"fig{n:02d}_{kind}.png", _figure(n, kind, d)) for n, kind in jobs]


def control(sim: Simulation, number: int | None = None) -> PaperFigure:
    """Fig. 2 / 8: desired vs. adaptive control, run 0 and the spread over runs. ``number``:
    the figure number in the title (default: the run's own numbering, sim1 or sim2)."""
    return _one("control", sim, number)


def control_error(sim: Simulation, number: int | None = None) -> PaperFigure:
    """Fig. 3 / 9: u − u_desired, mean and root-mean-square band over runs."""
    return _one("control_error", sim, number)


def model_selection(sim: Simulation, number: int | None = None) -> PaperFigure:
    """Fig. 4 / 7: the mean posterior of every hypothesis vs. time."""
    return _one("model_selection", sim, number)


def orientation(sim: Simulation, number: int | None = None) -> PaperFigure:
    """Fig. 5 / 10: true heading, fused estimate and command, run 0."""
    return _one("orientation", sim, number)


def orientation_mse(sim: Simulation, number: int | None = None) -> PaperFigure:
    """Fig. 6 / 11: the eq. (10) mean square error of the heading estimate over runs."""
    return _one("orientation_mse", sim, number)


def _one(kind: str, sim: Simulation, number: int | None) -> PaperFigure:
    d = _prepare(sim.arrays, sim.summary)
    if number is None:
        (numbering,) = _numberings("auto", len(d.segments))
        number = next(n for n, k in NUMBERING[numbering] if k == kind)
    return _figure(number, kind, d)


def figure_names(which: Which | str, n_segments: int) -> list[str]:
    """File names :func:`write_figures` writes for ``which`` and a run with ``n_segments``."""
    sets = _numberings(which, n_segments)
    return [f"fig{n:02d}_{k}.png" for n, k in sorted(p for s in sets for p in NUMBERING[s])]


def _numberings(which: str, n_segments: int) -> list[str]:
    if which == "auto":
        return ["sim1" if n_segments <= 1 else "sim2"]
    if which == "all":
        return ["sim1", "sim2"]
    if which in NUMBERING:
        return [which]
    raise ValueError(f"which = {which!r}: expected one of auto, sim1, sim2, all")


# --------------------------------------------------------------------------- data


def _prepare(arrays: dict[str, NDArray[Any]], summary: dict[str, Any]) -> _Data:
    missing = [k for k in ("t", "u", "u_desired", "x_true", "x_hat", "posterior", "psi_cmd")
               if k not in arrays]
    if missing:
        raise ValueError(f"arrays missing for the figures: {missing}")
    t = np.asarray(arrays["t"], dtype=float)
    mc = int(np.asarray(arrays["u"]).shape[0])
    H = int(np.asarray(arrays["posterior"]).shape[-1])

    bank = outputs.bank_parameters(summary, H)
    grid_columns = 0
    if bank is not None:
        _, J, C = bank
        shown = _varying(J, C)
        labels = [_parameters(j, c, shown) for j, c in zip(J, C, strict=True)]
        n_J, n_C = np.unique(J).size, np.unique(C).size
        if n_C > 1 and n_J * n_C == H:
            grid_columns = n_J
    else:
        shown, labels = (True, False), [f"hypothesis {i}" for i in range(H)]
    model = summary.get("model")
    reference = (0, "heading", "deg")
    parameters = (("J", UNITS["J"]), ("C", UNITS["C"]))
    control_unit = UNITS["u"]
    system, state, known = "AUV", "Orientation", "true J known"
    if isinstance(model, dict):  # another model: its parameters, states and units
        hyps = summary.get("hypotheses") or []
        if len(hyps) == H:
            labels = [_theta_label(h.get("theta", {}), model["parameters"], hyps)
                      for h in hyps]
        i = model["states"].index(model["reference"])
        reference = (i, model["reference"], model["units"][i])
        parameters = tuple(model["parameters"].items())
        control_unit = str(model.get("control_unit", ""))
        system = str(summary.get("scenario") or "model")
        state = model["reference"].capitalize()
        known = f"true {', '.join(model['parameters'])} known"
    if "bank_J" in arrays or "bank_theta" in arrays:  # a moving bank: a column is a slot
        labels = [f"slot {i}" for i in range(H)]
    if H <= 10:
        colors: list[Any] = [f"C{i}" for i in range(H)]
    else:
        from matplotlib import colormaps

        colors = [colormaps["viridis"](x) for x in np.linspace(0.0, 0.95, H)]

    parts = [str(summary.get("scenario", "run")), f"{mc} run{'s' if mc != 1 else ''}"]
    if summary.get("engine"):
        parts.insert(1, f"{summary['engine']} engine")
    if summary.get("seed") is not None:
        parts.append(f"seed {summary['seed']}")
    return _Data(arrays=arrays, t=t, mc=mc, segments=_segments(arrays, summary, t),
                 hyp_labels=labels, hyp_colors=colors, shown=shown,
                 grid_columns=grid_columns, meta=" · ".join(parts),
                 kept=outputs.control_ticks(arrays["x_hat"]), reference=reference,
                 parameters=parameters, control_unit=control_unit, system=system,
                 state=state, known=known)


def _theta_label(theta: dict[str, float], units: dict[str, str],
                 hyps: list[dict[str, Any]], sign: str = "=") -> str:
    """"J = 0.01 kg m^2": the parameters that vary across the bank ``hyps`` (the first one
    when none does), with their units."""
    varying = [p for p in units if len({h.get("theta", {}).get(p) for h in hyps}) > 1]
    return ", ".join(f"{p} {sign} {float(theta[p]):g} {units[p]}".rstrip()
                     for p in (varying or list(units)[:1]) if p in theta)


def _varying(J: Array, C: Array) -> tuple[bool, bool]:
    """Whether the labels show J and C: each one that takes several values across the bank
    (J alone when neither does)."""
    def varies(a: Array) -> bool:
        return bool(np.unique(a[np.isfinite(a)]).size > 1)

    return varies(J) or not varies(C), varies(C)


def _parameters(J: float | None, C: float | None, shown: tuple[bool, bool],
                sign: str = "=") -> str:
    """"J = 2560 lb·ft², C = 150 lb·ft²/s": the parameters ``shown``, with their units."""
    parts = [f"{name} {sign} {float(v):g} {UNITS[name]}"
             for name, v, show in (("J", J, shown[0]), ("C", C, shown[1]))
             if show and v is not None and math.isfinite(float(v))]
    return ", ".join(parts)


def _segments(
    arrays: dict[str, NDArray[Any]], summary: dict[str, Any], t: Array
) -> list[dict[str, Any]]:
    """The stretches of constant true J: from the summary, else from ``J_true``."""
    segs = summary.get("segments")
    if segs:
        return [dict(s) for s in segs]
    J = arrays.get("J_true")
    if J is None or np.size(J) == 0:
        return [{"t_start_s": float(t[0]) if t.size else 0.0}]
    return [outputs.segment_entry(seg, t, []) for seg in outputs.segments(J)]


# --------------------------------------------------------------------------- drawing


def _figure(number: int, kind: str, d: _Data) -> PaperFigure:
    fig = PaperFigure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    windows = _zoom_windows(d) if kind in ZOOMED else []
    if windows:
        gs = fig.add_gridspec(len(windows), 2, width_ratios=(3.0, 1.0))
        ax = fig.add_subplot(gs[:, 0])
        zooms = [fig.add_subplot(gs[i, 1]) for i in range(len(windows))]
    else:
        ax = fig.add_subplot()
        zooms = []
    caption = CAPTIONS[kind].format(mc=d.mc, system=d.system, state=d.state)
    fig.suptitle(f"Fig. {number}.  {caption}", fontsize=12, fontweight="bold")
    ax.set_title(d.meta, loc="right", fontsize=8, color="0.4")
    series = DRAWERS[kind](ax, d, True)
    _style(ax, d)
    ax.set_xlabel("time (s)")
    for zax, (a, b) in zip(zooms, windows, strict=True):
        DRAWERS[kind](zax, d, False)
        _style(zax, d)
        zax.set_xlim(a, b)
        _fit_y(zax, d.t, series, a, b)
        zax.set_title(f"zoom {a:g}–{b:g} s", fontsize=8, color="0.3")
        zax.tick_params(labelsize=7)
        ax.axvspan(a, b, color="#f2c14e", alpha=0.12, linewidth=0, zorder=0)
    if zooms:
        zooms[-1].set_xlabel("time (s)", fontsize=8)
    return fig


def _style(ax: Axes, d: _Data) -> None:
    ax.grid(True, color="0.85", linewidth=0.6)
    ax.set_axisbelow(True)
    if d.t.size:
        ax.set_xlim(float(d.t[0]), float(d.t[-1]))


def _zoom_windows(d: _Data, most: int = 3) -> list[tuple[float, float]]:
    """A window on the start of each segment (the identification transient), at most
    ``most`` of them: from :data:`ZOOM_BEFORE` before the start until the segment's
    ``time_to_p90_s`` plus a margin (:data:`ZOOM_MARGIN`, :data:`ZOOM_MARGIN_FRACTION`), or
    :data:`ZOOM_UNIDENTIFIED` after the start if the true hypothesis never reached 0.9."""
    if d.t.size < 2:
        return []
    t0, t1 = float(d.t[0]), float(d.t[-1])
    out = []
    for seg in d.segments[:most]:
        ts = float(seg["t_start_s"])
        t09 = seg.get("time_to_p90_s")
        width = (ZOOM_UNIDENTIFIED if t09 is None
                 else float(t09) + max(ZOOM_MARGIN, ZOOM_MARGIN_FRACTION * float(t09)))
        a = max(t0, ts - (ZOOM_BEFORE if ts > t0 else 0.0))
        b = min(t1, ts + width)
        if b > a:
            out.append((a, b))
    return out


def _fit_y(ax: Axes, t: Array, series: list[NDArray[Any]], a: float,
           b: float) -> None:
    """Y limits from the plotted series inside [a, b] (none: keep the drawer's limits)."""
    m = (t >= a) & (t <= b)
    if not series or not m.any():
        return
    window = np.concatenate([np.asarray(s)[m] for s in series])
    window = window[np.isfinite(window)]  # gaps
    if not window.size:
        return
    lo, hi = float(np.min(window)), float(np.max(window))
    pad = 0.08 * (hi - lo) if hi > lo else 0.5
    ax.set_ylim(lo - pad, hi + pad)


def _mark_segments(ax: Axes, d: _Data, annotate: bool = False) -> None:
    """A dotted vertical line at the start of every later segment (optionally its new truth)."""
    trans = ax.get_xaxis_transform()
    for seg in d.segments[1:]:
        ts = float(seg["t_start_s"])
        ax.axvline(ts, color=C_SEG, linestyle=":", linewidth=1.3, zorder=1)
        theta = seg.get("theta_true")
        label = (", ".join(f"{k} → {float(v):g}" for k, v in theta.items())
                 if isinstance(theta, dict)
                 else _parameters(seg.get("J_true"), seg.get("C_true"), d.shown, sign="→"))
        if annotate and label:
            ax.annotate(label, xy=(ts, 1.0), xycoords=trans, xytext=(4, -4),
                        textcoords="offset points", ha="left", va="top", fontsize=8.5,
                        color=C_SEG, bbox={"boxstyle": "round,pad=0.2", "fc": "white",
                                           "ec": "none", "alpha": 0.85})


Series = list[NDArray[Any]]


def _bottom_legend(ax: Axes, ncols: int, handles: Sequence[Any] | None = None,
                   **kw: Any) -> None:
    """The legend below the plot, outside the data, so it never hides a curve: of ``handles``
    (default: the axes' labelled artists)."""
    fig = ax.get_figure()
    if handles is None:
        handles = ax.get_legend_handles_labels()[0]
    if fig is not None and handles:
        fig.legend(handles=list(handles), loc="outside lower center", ncols=ncols, fontsize=8,
                   frameon=False, **kw)


def _control(ax: Axes, d: _Data, main: bool) -> Series:
    u, ud, t = d.arrays["u"], d.arrays["u_desired"], d.t
    series: Series = [u[0], ud[0]]
    if d.mc > 1:
        lo, hi = np.percentile(u, [5.0, 95.0], axis=0)
        ax.fill_between(t, lo, hi, color=C_MEAN, alpha=0.15, linewidth=0,
                        label=f"adaptive, 5–95 % of {d.mc} runs")
        ax.plot(t, u.mean(axis=0), color=C_MEAN, linewidth=1.0, alpha=0.8,
                label="adaptive, mean over runs")
        series += [lo, hi]
    ax.plot(t, ud[0], color=C_TRUE, linewidth=1.6, label=f"desired ({d.known}), run 0")
    ax.plot(t, u[0], color=C_ADAPT, linewidth=1.1, linestyle=(0, (4, 2)),
            label="adaptive, run 0")
    _mark_segments(ax, d)
    if main:
        ax.set_ylabel(f"control u{d.u_unit}")
        _bottom_legend(ax, ncols=4)
    return series


def _control_error(ax: Axes, d: _Data, main: bool) -> Series:
    e = np.where(d.kept, d.arrays["u"] - d.arrays["u_desired"], np.nan)  # gaps: no control
    t = d.t
    if d.mc > 1:
        rms = np.sqrt(np.mean(e**2, axis=0))
        mean = e.mean(axis=0)
        ax.fill_between(t, -rms, rms, color=C_MEAN, alpha=0.22, linewidth=0,
                        label=f"± root mean square over {d.mc} runs")
        ax.plot(t, e[0], color=C_CMD, linewidth=0.7, alpha=0.9, label="run 0")
        ax.plot(t, mean, color=C_ADAPT, linewidth=1.3, label="mean over runs")
        total = outputs.rms(e[:, d.kept])
        series: Series = [rms, -rms, mean, e[0]]
    else:
        mag = np.abs(e[0])
        ax.fill_between(t, -mag, mag, color=C_MEAN, alpha=0.22, linewidth=0,
                        label="± |error|")
        ax.plot(t, e[0], color=C_ADAPT, linewidth=1.1, label="run 0")
        total = outputs.rms(e[0, d.kept])
        series = [mag, -mag]
    ax.axhline(0.0, color=C_TRUE, linewidth=0.8)
    _mark_segments(ax, d)
    if main:
        ax.set_ylabel(f"u − u_desired{d.u_unit}")
        overall = math.nan if total is None else total
        unit = f" {d.control_unit}" if d.control_unit else ""
        ax.plot([], [], " ", label=f"(overall root mean square {overall:.3g}{unit})")
        d.gaps_label(ax)
        _bottom_legend(ax, ncols=4)
    return series


def _model_selection(ax: Axes, d: _Data, main: bool) -> Series:
    post, t = d.arrays["posterior"], d.t
    mean_post = post.mean(axis=0)  # (S, H); NaN (a gap) at the ticks without control
    ax.set_ylim(-0.03, 1.05)
    alive = d.arrays.get("alive")
    extra: list[Any] = []
    if alive is not None and np.shape(alive) == mean_post.shape:
        extra = _shade_not_alive(ax, d, np.asarray(alive, dtype=bool))
    ax.axhline(0.9, color="0.55", linestyle="--", linewidth=0.8, zorder=1)
    lines = []
    for i in range(mean_post.shape[1]):
        (line,) = ax.plot(t, mean_post[:, i], color=d.hyp_colors[i], linewidth=1.8,
                          label=d.hyp_labels[i])
        lines.append(line)
    _mark_segments(ax, d, annotate=main)
    for seg in d.segments:
        t09, k = seg.get("time_to_p90_s"), seg.get("true_index")
        if t09 is None or k is None:
            continue
        ti = float(seg["t_start_s"]) + float(t09)
        ax.plot([ti], [0.9], marker="o", markersize=6 if main else 4.5,
                markerfacecolor="white", markeredgecolor=d.hyp_colors[int(k)],
                markeredgewidth=1.6, zorder=5)
        if main:
            right = d.t.size > 0 and ti > float(d.t[0]) + 0.6 * float(d.t[-1] - d.t[0])
            ax.annotate(f"true hypothesis ≥ 0.9 after {float(t09):.3g} s\n"
                        f"({d.hyp_labels[int(k)]})", xy=(ti, 0.9),
                        xytext=(-10 if right else 10, -26), textcoords="offset points",
                        fontsize=8, ha="right" if right else "left",
                        arrowprops={"arrowstyle": "-", "color": "0.35", "linewidth": 0.8},
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7",
                              "alpha": 0.9})
    if main:
        ax.set_ylabel("mean posterior probability" if d.mc > 1 else "posterior probability")
        if d.gaps:
            extra.append(Patch(facecolor="none", edgecolor="none", label=d.gaps))
        title = "hypotheses" + (f", mean of {d.mc} runs" if d.mc > 1 else "")
        if len(lines) <= LEGEND_INSIDE_MAX:
            ax.legend(handles=lines + extra, loc="center right", fontsize=8, framealpha=0.9,
                      title=title, title_fontsize=8)
        else:  # a large bank: below the plot, outside the data
            ncols = _legend_columns(d)
            _bottom_legend(ax, ncols, _row_major(lines + extra, ncols), title=title,
                           title_fontsize=8)
    return []  # zooms keep the full probability range


def _legend_columns(d: _Data) -> int:
    """Columns of a large bank's legend: as many as its longest label fits across the figure,
    and one per value of J in a J × C grid when they fit (a row per C)."""
    longest = max(len(label) for label in d.hyp_labels)
    # 8 pt text: about 4.4 pt a character, plus 30 pt of line sample and padding per entry
    fit = max(1, min(len(d.hyp_labels), int(72 * FIGSIZE[0] * 0.95 // (4.4 * longest + 30))))
    return d.grid_columns if 0 < d.grid_columns <= fit else fit


def _row_major(handles: list[Any], ncols: int) -> list[Any]:
    """``handles`` reordered so that a legend, which fills its columns one after the other,
    reads them row by row."""
    n = len(handles)
    nrows = -(-n // ncols)
    return [handles[r * ncols + c] for c in range(ncols) for r in range(nrows)
            if r * ncols + c < n]


def _shade_not_alive(ax: Axes, d: _Data, alive: BoolArray) -> list[Any]:
    """Grey spans where some hypothesis was not alive, and below the zero line one bar per
    hypothesis, in its colour, over the ticks at which it was not alive."""
    any_dead: BoolArray = np.logical_not(np.all(alive, axis=1))
    if not any_dead.any():
        return []
    t = d.t
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    for k0, k1 in _runs(any_dead):
        ax.axvspan(float(t[k0]), float(t[k1 - 1]) + dt, color="0.5", alpha=0.18,
                   linewidth=0, zorder=0)
    H = alive.shape[1]
    for i in range(H):
        spans = [(float(t[k0]), (k1 - k0) * dt) for k0, k1 in _runs(np.logical_not(alive[:, i]))]
        if spans:
            ax.broken_barh(spans, (_BAR0 - _BAR * (i + 1), 0.75 * _BAR),
                           facecolors=d.hyp_colors[i], zorder=4)
    ax.axhline(_BAR0, color="0.6", linewidth=0.6)
    ax.set_ylim(_BAR0 - _BAR * H - 0.01, 1.05)
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    return [Patch(facecolor="0.5", alpha=0.35, label="not alive (bars below 0: which)")]


_BAR0, _BAR = -0.04, 0.035  # the strip of not-alive bars under the posterior


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[k0, k1) index ranges where ``mask`` is True."""
    m = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _orientation(ax: Axes, d: _Data, main: bool) -> Series:
    t, (r, name, unit) = d.t, d.reference
    x, xh, cmd = d.arrays["x_true"][0, :, r], d.arrays["x_hat"][0, :, r], d.arrays["psi_cmd"]
    cmd_label = "command ψ_cmd" if name == "heading" else f"{name} command"
    ax.plot(t, cmd, color=C_CMD, linewidth=1.2, linestyle="--", label=cmd_label)
    ax.plot(t, x, color=C_TRUE, linewidth=1.8, label=f"actual x{r + 1}, run 0")
    ax.plot(t, xh, color=C_ADAPT, linewidth=1.0, linestyle=(0, (4, 2)),
            label=f"adaptive estimate x̂{r + 1}, run 0")
    _mark_segments(ax, d)
    lo = float(min(np.min(x), np.min(cmd)))
    hi = float(max(np.max(x), np.max(cmd)))
    pad = 0.12 * (hi - lo or 1.0)
    ax.set_ylim(lo - pad, hi + 2.2 * pad)  # room for the legend above the curves
    if main:
        ax.set_ylabel(f"{name} ({unit})")
        d.gaps_label(ax)
        ax.legend(loc="upper center", fontsize=8, framealpha=0.9, ncols=3)
    return [x, xh, cmd]


def _orientation_mse(ax: Axes, d: _Data, main: bool) -> Series:
    t, (r, _, unit) = d.t, d.reference
    err2 = (d.arrays["x_true"][..., r] - d.arrays["x_hat"][..., r]) ** 2
    mse = err2.mean(axis=0)  # NaN (a gap) at the ticks without control
    ax.plot(t, mse, color=C_ADAPT, linewidth=1.2,
            label=f"mean over {d.mc} run{'s' if d.mc != 1 else ''} of "
                  f"(x{r + 1} − x̂{r + 1})², eq. (10)")
    kept = mse[d.kept]
    if kept.size:
        avg = float(np.mean(kept))
        ax.axhline(avg, color=C_MEAN, linestyle="--", linewidth=1.0,
                   label=f"time average {avg:.3g} {unit}²")
    top = float(np.max(kept)) if kept.size else 1.0
    R = d.arrays.get("R")
    if R is not None and np.size(R) == 1:
        ax.axhline(float(R), color=C_CMD, linestyle=":", linewidth=1.2,
                   label=f"R = {float(R):g} {unit}² (raw measurement)")
        top = max(top, float(R))
    _mark_segments(ax, d)
    ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
    if main:
        ax.set_ylabel(f"mean square error ({unit}²)")
        d.gaps_label(ax)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    return [mse]


DRAWERS: dict[str, Callable[[Axes, _Data, bool], Series]] = {
    "control": _control,
    "control_error": _control_error,
    "model_selection": _model_selection,
    "orientation": _orientation,
    "orientation_mse": _orientation_mse,
}

#: Plots that get a column of zooms on the start of each segment.
ZOOMED = frozenset({"control", "control_error", "model_selection"})

__all__: Sequence[str] = (
    "BANK_FIGURE", "CAPTIONS", "NUMBERING", "PaperFigure", "bank_over_time", "control",
    "control_error", "figure_names",
    "model_selection", "orientation", "orientation_mse", "paper_figures", "write_figures",
)
