"""The paper's figures: numbering rule, valid PNG files, the `pac figures` command, the Figure
objects of the Python API (``pac.figures``), hypothesis labels with units and zoom windows that
follow identification."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import BASE_SCENARIO, merged
from matplotlib import image
from matplotlib.figure import Figure

from pac.cli.main import main
from pac.core import scenario
from pac.engine import figures, outputs
from pac.engine.figures import figure_names, write_figures
from pac.engine.result import Simulation
from pac.engine.simulate import simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

SIM1_FILES = ["fig02_control.png", "fig03_control_error.png", "fig04_model_selection.png",
              "fig05_orientation.png", "fig06_orientation_mse.png"]
SIM2_FILES = ["fig07_model_selection.png", "fig08_control.png", "fig09_control_error.png",
              "fig10_orientation.png", "fig11_orientation_mse.png"]


@pytest.fixture(scope="module")
def sim2() -> Simulation:
    """A short Simulation II: the change of J at 30 s is inside the 40 s."""
    return simulate(scenario.load("sim2").with_duration(40), mc=4, seed=1, compare=False)


@pytest.fixture(scope="module")
def sim1() -> Simulation:
    return simulate(scenario.load("sim1").with_duration(15), mc=3, seed=2, compare=False)


@pytest.fixture(scope="module")
def sim2_dir(sim2: Simulation, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim2")
    outputs.write(out, sim2.arrays, sim2.summary)
    return out


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 10_000, path  # a drawn figure, not an empty canvas
    img = image.imread(path)
    height, width = img.shape[:2]
    assert (width, height) == (960, 540), path  # 8 x 4.5 in at 120 dpi
    assert img.ndim == 3 and float(np.ptp(img[..., :3])) > 0.5, path  # has contrast


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_sim2_auto_writes_figures_7_to_11(sim2: Simulation, tmp_path: Path) -> None:
    assert len(sim2.summary["segments"]) == 2
    paths = write_figures(sim2.arrays, sim2.summary, tmp_path)
    assert [p.name for p in paths] == SIM2_FILES
    assert all(p.parent == tmp_path for p in paths)
    for p in paths:
        assert_png(p)
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted(SIM2_FILES)


@pytest.mark.slow  # five PNGs: 2.1 s of CPU; in `make test`
def test_sim1_auto_writes_figures_2_to_6(sim1: Simulation, tmp_path: Path) -> None:
    assert len(sim1.summary["segments"]) == 1
    paths = write_figures(sim1.arrays, sim1.summary, tmp_path / "new" / "dir")
    assert [p.name for p in paths] == SIM1_FILES
    for p in paths:
        assert_png(p)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_all_writes_both_numberings_from_the_same_data(sim2: Simulation, tmp_path: Path) -> None:
    paths = write_figures(sim2.arrays, sim2.summary, tmp_path, which="all")
    assert [p.name for p in paths] == sorted(SIM1_FILES + SIM2_FILES)
    for p in paths:
        assert_png(p)


def test_numbering_rule() -> None:
    assert figure_names("sim1", 2) == SIM1_FILES
    assert figure_names("sim2", 1) == SIM2_FILES
    assert figure_names("all", 1) == sorted(SIM1_FILES + SIM2_FILES)
    assert figure_names("auto", 1) == SIM1_FILES
    assert figure_names("auto", 2) == SIM2_FILES
    assert figure_names("auto", 3) == SIM2_FILES
    with pytest.raises(ValueError, match="which"):
        figure_names("sim3", 1)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_without_summary_segments_come_from_J_true(sim2: Simulation, tmp_path: Path) -> None:
    paths = write_figures(sim2.arrays, {}, tmp_path)
    assert [p.name for p in paths] == SIM2_FILES


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_distributed_run_with_alive_mask(sim2: Simulation, tmp_path: Path) -> None:
    one_run = ("z", "u", "u_desired", "x_true", "x_hat", "posterior")
    arrays: dict[str, Any] = {k: (v[:1] if k in one_run else v) for k, v in sim2.arrays.items()}
    S, H = arrays["posterior"].shape[1:]
    alive = np.ones((S, H), dtype=bool)
    alive[50:80, 1] = False
    alive[320:330, 0] = False
    arrays["alive"] = alive
    summary = dict(sim2.summary, mc=1, engine="distributed")
    paths = write_figures(arrays, summary, tmp_path)
    assert [p.name for p in paths] == SIM2_FILES
    for p in paths:
        assert_png(p)


def test_missing_arrays_are_a_clear_error(sim2: Simulation, tmp_path: Path) -> None:
    arrays = {k: v for k, v in sim2.arrays.items() if k != "posterior"}
    with pytest.raises(ValueError, match="posterior"):
        write_figures(arrays, sim2.summary, tmp_path)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_cli_writes_into_the_run_directory(
    sim2_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["figures", str(sim2_dir)]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(sim2_dir / name) for name in SIM2_FILES]
    for name in SIM2_FILES:
        assert_png(sim2_dir / name)


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_cli_out_and_which(
    sim2_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "png"
    assert main(["figures", str(sim2_dir), "--out", str(out), "--which", "sim1"]) == 0
    assert sorted(f.name for f in out.iterdir()) == SIM1_FILES
    assert len(capsys.readouterr().out.split()) == 5


def test_cli_directory_without_runs_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["figures", str(tmp_path)]) == 2
    assert "runs.npz" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_cli_run_is_for_a_recording(sim2_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--run picks a run of an MCAP recording; a run directory holds one run."""
    assert main(["figures", str(sim2_dir), "--run", "r1"]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err


def test_cli_help_describes_the_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["figures", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "fig07" in text and "--which" in text and "examples" in text


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_ticks_without_control_are_gaps_not_zeros(sim2: Simulation, tmp_path: Path) -> None:
    """A distributed run's missed ticks hold NaN estimates
    (pac.plant.service.TrajectoryRecorder): every estimate and error curve has a gap there
    (NaN in the line's data, which matplotlib does not draw), the means leave them out, and
    the legends say how many ticks were left out.
    Reference: the same means computed here over the kept ticks."""
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from pac.engine import figures

    one_run = ("z", "u", "u_desired", "x_true", "x_hat", "posterior")
    arrays: dict[str, Any] = {k: (np.array(v[:1], dtype=float) if k in one_run else v)
                              for k, v in sim2.arrays.items()}
    gap = np.arange(100, 120)  # 2 s without control
    arrays["x_hat"][0, gap] = np.nan
    arrays["posterior"][0, gap] = np.nan
    kept = np.ones(arrays["t"].shape, dtype=bool)
    kept[gap] = False
    summary = dict(sim2.summary, mc=1, engine="distributed")
    d = figures._prepare(arrays, summary)

    def draw(kind: str) -> Axes:
        ax = Figure().add_subplot()
        figures.DRAWERS[kind](ax, d, True)
        return ax

    def line(ax: Axes, label: str) -> np.ndarray:
        (ln,) = [ln for ln in ax.get_lines() if ln.get_label().startswith(label)]
        return np.asarray(ln.get_ydata(), dtype=float)

    def labels(ax: Axes) -> list[str]:
        return [str(ln.get_label()) for ln in ax.get_lines()]

    note = "gaps: 20 ticks without control left out"
    x_hat = line(draw("orientation"), "adaptive estimate")
    assert np.isnan(x_hat[gap]).all() and np.isfinite(x_hat[kept]).all()
    ax = draw("orientation_mse")
    mse = line(ax, "mean over")
    assert np.isnan(mse[gap]).all()
    err2 = (arrays["x_true"][0, :, 0] - arrays["x_hat"][0, :, 0]) ** 2
    avg = float(np.mean(err2[kept]))
    assert f"time average {avg:.3g} deg²" in labels(ax) and note in labels(ax)
    ax = draw("model_selection")
    for h in summary["hypotheses"]:
        p = line(ax, f"J = {float(h['J']):g}")
        assert np.isnan(p[gap]).all() and np.isfinite(p[kept]).all()
    legend = ax.get_legend()
    assert legend is not None and note in [t.get_text() for t in legend.get_texts()]
    ax = draw("control_error")
    e = line(ax, "run 0")
    assert np.isnan(e[gap]).all()
    e_ref = (arrays["u"] - arrays["u_desired"])[0, kept]
    assert f"(overall root mean square {float(np.sqrt(np.mean(e_ref**2))):.3g} V)" in labels(ax)
    paths = write_figures(arrays, summary, tmp_path)  # and whole figures draw (no warning)
    for path in paths:
        assert_png(path)


# --------------------------------------------------------------------------- the Python API


#: A J × C grid of 3 × 2 hypotheses (ids j<i>c<j>) around the truth J0, C = 150, over 10 s.
GRID = scenario.from_dict(merged(BASE_SCENARIO, {
    "duration": 10.0, "hypotheses": {"J_factors": [1.0, 2.0, 4.0], "C": [100.0, 150.0]}}))


@pytest.fixture(scope="module")
def grid() -> Simulation:
    return simulate(GRID, mc=2, seed=0, compare=False)


def legend_texts(fig: Figure) -> list[str]:
    legends = [*fig.legends, *(leg for ax in fig.axes if (leg := ax.get_legend()) is not None)]
    return [t.get_text() for leg in legends for t in leg.get_texts()]


def test_grid_labels_carry_J_and_C_with_units_outside_the_data(grid: Simulation) -> None:
    """Reference: the scenario's hypotheses and the units of docs/model-assumptions.md."""
    fig = figures.model_selection(grid)
    assert isinstance(fig, Figure)
    expected = [f"J = {h.J:g} lb·ft², C = {h.C:g} lb·ft²/s" for h in GRID.hypotheses]
    assert expected[0] == "J = 2560 lb·ft², C = 100 lb·ft²/s" and len(expected) == 6
    main_ax = fig.axes[0]
    assert main_ax.get_legend() is None  # 6 hypotheses: not inside the data area
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    assert sorted(texts) == sorted(expected)
    assert not any("(j" in t for t in legend_texts(fig))  # no ids repeated in the labels
    fig.canvas.draw()
    assert legend.get_window_extent().y1 <= main_ax.get_window_extent().y0  # below the plot
    # one column per J, a row per C: read row by row, as drawn, the legend is the grid
    boxes = [(-t.get_window_extent().y0, t.get_window_extent().x0, t.get_text())
             for t in legend.get_texts()]
    rows: dict[float, list[tuple[float, str]]] = {}
    for y, x, text in boxes:
        rows.setdefault(round(y), []).append((x, text))
    assert [[text for _, text in sorted(r)] for _, r in sorted(rows.items())] == [
        expected[:3], expected[3:]]


def test_sim1_labels_show_J_alone_and_the_legend_stays_inside(sim1: Simulation) -> None:
    fig = figures.model_selection(sim1)
    legend = fig.axes[0].get_legend()
    assert legend is not None and not fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts == ["J = 2560 lb·ft²", "J = 5120 lb·ft²", "J = 7680 lb·ft²",
                     "J = 10240 lb·ft²"]


def test_every_figure_function_returns_a_figure(sim1: Simulation) -> None:
    made = {kind: getattr(figures, kind)(sim1) for kind in figures.DRAWERS}
    for kind, fig in made.items():
        assert isinstance(fig, figures.PaperFigure), kind
        number = dict((k, n) for n, k in figures.NUMBERING["sim1"])[kind]
        assert fig.get_suptitle().startswith(f"Fig. {number}."), kind
    assert figures.control(sim1, number=8).get_suptitle().startswith("Fig. 8.")
    png = made["orientation"]._repr_png_()  # what IPython displays inline
    assert png[:8] == PNG_MAGIC and image.imread(io.BytesIO(png)).shape[:2] == (540, 960)
    title = made["orientation_mse"].get_suptitle()
    assert "MCR" not in title and "over 3 Monte Carlo Runs" in title
    assert made["orientation_mse"].axes[0].get_ylabel() == "mean square error (deg²)"


def test_paper_figures_are_the_files_write_figures_writes(sim1: Simulation) -> None:
    made = figures.paper_figures(sim1)
    assert list(made) == SIM1_FILES
    assert list(figures.paper_figures(sim1, which="all")) == sorted(SIM1_FILES + SIM2_FILES)


def zoom_limits(fig: Figure) -> list[tuple[float, float]]:
    return [tuple(float(x) for x in ax.get_xlim()) for ax in fig.axes[1:]]


def test_zoom_follows_identification_after_the_change() -> None:
    """sim2 with an actuator limit of 2 V identifies 4·J0 more than 5.5 s after the change
    (docs/model-assumptions.md: 12.9 s over 100 runs): the zoom reaches past it, to
    time_to_p90_s plus its margin, instead of the fixed 5.5 s."""
    sc = dataclasses.replace(scenario.load("sim2", 60.0), u_max=2.0)
    sim = simulate(sc, mc=4, seed=1, compare=False)
    first, change = sim.summary["segments"]
    t09 = change["time_to_p90_s"]
    assert t09 is not None and t09 > 5.5  # the precondition of this test
    expected_end = 30.0 + t09 + max(figures.ZOOM_MARGIN, figures.ZOOM_MARGIN_FRACTION * t09)
    for kind in figures.ZOOMED:
        windows = zoom_limits(getattr(figures, kind)(sim))
        assert len(windows) == 2, kind
        (a0, b0), (a1, b1) = windows
        assert a0 == 0.0 and b0 == pytest.approx(first["time_to_p90_s"] + 1.0)
        assert a1 == 29.5 and b1 == pytest.approx(expected_end), kind
        assert b1 > 30.0 + 5.5 and b1 >= 30.0 + t09


def test_zoom_falls_back_to_five_seconds_when_never_identified(sim2: Simulation) -> None:
    segments = [dict(seg, **{"time_to_p90_s": None}) for seg in sim2.summary["segments"]]
    fig = figures.control(Simulation(sim2.arrays, dict(sim2.summary, segments=segments)))
    assert zoom_limits(fig) == [(0.0, 5.0), (29.5, 35.0)]


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
def test_a_moving_bank_gets_its_bank_figure(tmp_path: Path) -> None:
    """`pac figures` of a moving bank's run (sim4 over 15 s, 2 runs) writes the paper's
    figures and bank_over_time.png: run 0's slots' J against t coloured by posterior, the
    true J over them; a fixed bank's run does not get it."""
    sim = simulate(scenario.load("sim4", duration=15.0), mc=2, seed=0, compare=False)
    run_dir = sim.save(tmp_path / "run")
    assert main(["figures", str(run_dir), "--out", str(tmp_path / "figs")]) == 0
    written = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert figures.BANK_FIGURE in written
    assert set(figure_names("auto", 1)) <= set(written)
    fig = figures.bank_over_time(sim)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    assert len(ax.collections) == sim["bank_J"].shape[-1]  # a scatter per slot
    offsets = np.concatenate([c.get_offsets()[:, 1] for c in ax.collections])
    assert set(np.unique(offsets)) == set(np.unique(sim["bank_J"][0]))
    colours = np.concatenate([c.get_array() for c in ax.collections])
    np.testing.assert_array_equal(colours, sim["posterior"][0].T.ravel())
    (true_line,) = ax.get_lines()[:1]
    np.testing.assert_array_equal(true_line.get_ydata(), sim["J_true"])
    fixed = simulate(scenario.load("sim1", duration=3.0), mc=1, seed=0, compare=False)
    paths = write_figures(fixed.arrays, fixed.summary, tmp_path / "fixed")
    assert figures.BANK_FIGURE not in [p.name for p in paths]
