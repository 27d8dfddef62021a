"""The paper's figures: numbering rule, valid PNG files, the `pac figures` command."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib import image

from pac.cli.main import main
from pac.core import scenario
from pac.engine import outputs
from pac.engine.figures import figure_names, write_figures
from pac.engine.simulate import Simulation, simulate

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
    """A distributed run's missed ticks hold NaN estimates (pac.plant.service.Recorder): every
    estimate and error curve has a gap there (NaN in the line's data, which matplotlib does not
    draw), the means leave them out, and the legends say how many ticks were left out.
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
    assert f"(overall rms {float(np.sqrt(np.mean(e_ref**2))):.3g} V)" in labels(ax)
    paths = write_figures(arrays, summary, tmp_path)  # and whole figures draw (no warning)
    for path in paths:
        assert_png(path)
