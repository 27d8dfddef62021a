"""The paper's figures 2-11 as PNG, drawn from the arrays and summary of docs/architecture.md §6.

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

Headless: figures are :class:`matplotlib.figure.Figure` objects on an Agg canvas, never
pyplot, so nothing global is touched and no display is needed.
"""

from __future__ import annotations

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

from pac.engine import outputs

Which = Literal["auto", "sim1", "sim2", "all"]

FIGSIZE = (8.0, 4.5)  # inches
DPI = 120

#: The paper's captions, by plot; ``{mc}`` is the number of Monte Carlo runs.
CAPTIONS = {
    "control": "AUV: Desired vs. Adaptive Control Signals",
    "control_error": "AUV: Error between Desired and Adaptive Control Signals",
    "model_selection": "Adaptive Filter: Model Selection",
    "orientation": "AUV Orientation: Actual vs. Adaptive Estimate",
    "orientation_mse": "AUV Orientation: Mean Square Error, {mc} MCR",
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


@dataclass(frozen=True)
class _Data:
    """What every plot needs, taken once from the arrays and the summary."""

    arrays: dict[str, NDArray[Any]]
    t: NDArray[np.float64]
    mc: int
    segments: list[dict[str, Any]]
    hyp_labels: list[str]
    hyp_colors: list[Any]
    meta: str
    kept: NDArray[np.bool_]  # (S,) the ticks that had a control (outputs.control_ticks)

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
    d = _prepare(arrays, summary)
    sets = _numberings(which, len(d.segments))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = sorted((n, kind) for s in sets for n, kind in NUMBERING[s])
    paths = []
    for number, kind in jobs:
        path = out / f"fig{number:02d}_{kind}.png"
        _draw(number, kind, d, path)
        paths.append(path)
    return paths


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

    hyps = summary.get("hypotheses") or []
    if len(hyps) == H:
        labels = [f"J = {float(h['J']):g}  ({h.get('id', i)})" for i, h in enumerate(hyps)]
    else:
        labels = [f"hypothesis {i}" for i in range(H)]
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
                 hyp_labels=labels, hyp_colors=colors, meta=" · ".join(parts),
                 kept=outputs.control_ticks(arrays["x_hat"]))


def _segments(
    arrays: dict[str, NDArray[Any]], summary: dict[str, Any], t: NDArray[np.float64]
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


def _draw(number: int, kind: str, d: _Data, path: Path) -> None:
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    windows = _zoom_windows(d) if kind in ZOOMED else []
    if windows:
        gs = fig.add_gridspec(len(windows), 2, width_ratios=(3.0, 1.0))
        ax = fig.add_subplot(gs[:, 0])
        zooms = [fig.add_subplot(gs[i, 1]) for i in range(len(windows))]
    else:
        ax = fig.add_subplot()
        zooms = []
    caption = CAPTIONS[kind].format(mc=d.mc)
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
    fig.savefig(path, format="png")


def _style(ax: Axes, d: _Data) -> None:
    ax.grid(True, color="0.85", linewidth=0.6)
    ax.set_axisbelow(True)
    if d.t.size:
        ax.set_xlim(float(d.t[0]), float(d.t[-1]))


def _zoom_windows(d: _Data, most: int = 3) -> list[tuple[float, float]]:
    """A window on the start of each segment (the identification transient), at most
    ``most`` of them: from just before the start to a little after identification."""
    if d.t.size < 2:
        return []
    t0, t1 = float(d.t[0]), float(d.t[-1])
    out = []
    for seg in d.segments[:most]:
        ts = float(seg["t_start_s"])
        t09 = seg.get("time_to_p90_s")
        width = 5.0 if t09 is None else min(max(math.ceil(float(t09) + 2.0), 3.0), 8.0)
        a = max(t0, ts - (0.5 if ts > t0 else 0.0))
        b = min(t1, ts + width)
        if b > a:
            out.append((a, b))
    return out


def _fit_y(ax: Axes, t: NDArray[np.float64], series: list[NDArray[Any]], a: float,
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
    """A dotted vertical line at the start of every later segment (optionally its new J)."""
    trans = ax.get_xaxis_transform()
    for seg in d.segments[1:]:
        ts = float(seg["t_start_s"])
        ax.axvline(ts, color=C_SEG, linestyle=":", linewidth=1.3, zorder=1)
        if annotate and seg.get("J_true") is not None:
            label = f"J → {float(seg['J_true']):g}"
            if seg.get("true_id"):
                label += f" ({seg['true_id']})"
            ax.annotate(label, xy=(ts, 1.0), xycoords=trans, xytext=(4, -4),
                        textcoords="offset points", ha="left", va="top", fontsize=8.5,
                        color=C_SEG, bbox={"boxstyle": "round,pad=0.2", "fc": "white",
                                           "ec": "none", "alpha": 0.85})


Series = list[NDArray[Any]]


def _bottom_legend(ax: Axes, ncols: int, **kw: Any) -> None:
    """The legend below the plot, outside the data, so it never hides a curve."""
    fig = ax.get_figure()
    handles, labels = ax.get_legend_handles_labels()
    if fig is not None and handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=ncols, fontsize=8,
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
    ax.plot(t, ud[0], color=C_TRUE, linewidth=1.6, label="desired (true J known), run 0")
    ax.plot(t, u[0], color=C_ADAPT, linewidth=1.1, linestyle=(0, (4, 2)),
            label="adaptive, run 0")
    _mark_segments(ax, d)
    if main:
        ax.set_ylabel("control u (V)")
        _bottom_legend(ax, ncols=4)
    return series


def _control_error(ax: Axes, d: _Data, main: bool) -> Series:
    e = np.where(d.kept, d.arrays["u"] - d.arrays["u_desired"], np.nan)  # gaps: no control
    t = d.t
    if d.mc > 1:
        rms = np.sqrt(np.mean(e**2, axis=0))
        mean = e.mean(axis=0)
        ax.fill_between(t, -rms, rms, color=C_MEAN, alpha=0.22, linewidth=0,
                        label=f"± rms over {d.mc} runs")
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
        ax.set_ylabel("u − u_desired (V)")
        overall = math.nan if total is None else total
        ax.plot([], [], " ", label=f"(overall rms {overall:.3g} V)")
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
            name = seg.get("true_id") or f"hypothesis {k}"
            ax.annotate(f"{name} ≥ 0.9 after {float(t09):.3g} s", xy=(ti, 0.9),
                        xytext=(10, -26), textcoords="offset points", fontsize=8, ha="left",
                        arrowprops={"arrowstyle": "-", "color": "0.35", "linewidth": 0.8},
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7",
                              "alpha": 0.9})
    if main:
        ax.set_ylabel("mean posterior probability" if d.mc > 1 else "posterior probability")
        if d.gaps:
            extra.append(Patch(facecolor="none", edgecolor="none", label=d.gaps))
        ax.legend(handles=lines + extra, loc="center right", fontsize=8, framealpha=0.9,
                  title="hypotheses" + (f", mean of {d.mc} runs" if d.mc > 1 else ""),
                  title_fontsize=8)
    return []  # zooms keep the full probability range


def _shade_not_alive(ax: Axes, d: _Data, alive: NDArray[np.bool_]) -> list[Any]:
    """Grey spans where some hypothesis was not alive, and below the zero line one bar per
    hypothesis, in its colour, over the ticks at which it was not alive."""
    any_dead: NDArray[np.bool_] = np.logical_not(np.all(alive, axis=1))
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


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[k0, k1) index ranges where ``mask`` is True."""
    m = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _orientation(ax: Axes, d: _Data, main: bool) -> Series:
    t = d.t
    x, xh, cmd = d.arrays["x_true"][0, :, 0], d.arrays["x_hat"][0, :, 0], d.arrays["psi_cmd"]
    ax.plot(t, cmd, color=C_CMD, linewidth=1.2, linestyle="--", label="command ψ_cmd")
    ax.plot(t, x, color=C_TRUE, linewidth=1.8, label="actual x1, run 0")
    ax.plot(t, xh, color=C_ADAPT, linewidth=1.0, linestyle=(0, (4, 2)),
            label="adaptive estimate x̂1, run 0")
    _mark_segments(ax, d)
    lo = float(min(np.min(x), np.min(cmd)))
    hi = float(max(np.max(x), np.max(cmd)))
    pad = 0.12 * (hi - lo or 1.0)
    ax.set_ylim(lo - pad, hi + 2.2 * pad)  # room for the legend above the curves
    if main:
        ax.set_ylabel("heading (deg)")
        d.gaps_label(ax)
        ax.legend(loc="upper center", fontsize=8, framealpha=0.9, ncols=3)
    return [x, xh, cmd]


def _orientation_mse(ax: Axes, d: _Data, main: bool) -> Series:
    t = d.t
    err2 = (d.arrays["x_true"][..., 0] - d.arrays["x_hat"][..., 0]) ** 2
    mse = err2.mean(axis=0)  # NaN (a gap) at the ticks without control
    ax.plot(t, mse, color=C_ADAPT, linewidth=1.2,
            label=f"mean over {d.mc} run{'s' if d.mc != 1 else ''} of (x1 − x̂1)², eq. (10)")
    kept = mse[d.kept]
    if kept.size:
        avg = float(np.mean(kept))
        ax.axhline(avg, color=C_MEAN, linestyle="--", linewidth=1.0,
                   label=f"time average {avg:.3g} deg²")
    top = float(np.max(kept)) if kept.size else 1.0
    R = d.arrays.get("R")
    if R is not None and np.size(R) == 1:
        ax.axhline(float(R), color=C_CMD, linestyle=":", linewidth=1.2,
                   label=f"R = {float(R):g} deg² (raw measurement)")
        top = max(top, float(R))
    _mark_segments(ax, d)
    ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
    if main:
        ax.set_ylabel("MSE (deg²)")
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

__all__: Sequence[str] = ("CAPTIONS", "NUMBERING", "figure_names", "write_figures")
