"""The Python API for scripts and notebooks: ``pac.simulate`` on a name, a path and a Scenario,
the result's data frames, ``save`` and ``pac.load`` (of directories written by the API, by
`pac simulate` and shaped like `pac run`'s), `pac export`, and a cheap ``import pac``.

Reference: the engine's own arrays (``pac.engine.simulate.simulate`` on the loaded scenario,
docs/architecture.md §6): every frame value checked here is read back from them.
"""

from __future__ import annotations

import importlib.metadata
import importlib.resources
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

import pac
from pac.cli.main import main
from pac.core import scenario
from pac.engine import frames, outputs
from pac.engine import simulate as engine
from pac.engine.result import Simulation


@pytest.fixture(scope="module")
def pd() -> ModuleType:
    """pandas, imported by the tests that read tables back (every xdist worker imports every
    test module; pandas costs about half a second)."""
    import pandas

    return pandas


MC, DURATION, SEED = 3, 5.0, 4


@pytest.fixture(scope="module")
def reference() -> Simulation:
    """The engine on the loaded Scenario: 3 runs of sim1 over 5 s (50 ticks, 4 hypotheses)."""
    return engine.simulate(scenario.load("sim1", DURATION), MC, SEED)


@pytest.fixture(scope="module")
def distributed_like(reference: Simulation) -> Simulation:
    """A run shaped like `pac run`'s (deploy/run.py, RunHandle.result): one run, the engine's
    arrays plus the distributed run's per-tick arrays, with hypothesis j2 out for 10 ticks."""
    one_run = ("z", "u", "u_desired", "x_true", "x_hat", "posterior")
    arrays: dict[str, Any] = {k: (v[:1] if k in one_run else v)
                              for k, v in reference.arrays.items()}
    S, H = arrays["posterior"].shape[1:]
    alive = np.ones((S, H), dtype=bool)
    alive[20:30, 1] = False
    missed = np.zeros(S, dtype=bool)
    missed[25] = True
    arrays.update(alive=alive, missed=missed, fallback=np.zeros(S, dtype=bool),
                  latency_s=np.linspace(1e-3, 2e-3, S), applied_fid=np.zeros(S, dtype=np.int8))
    return Simulation(arrays, dict(reference.summary, engine="distributed", mc=1))


def assert_same_run(a: Simulation, b: Simulation) -> None:
    assert sorted(a.arrays) == sorted(b.arrays)
    for key in a.arrays:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert a[key].dtype == b[key].dtype, key


# --------------------------------------------------------------------------- pac.simulate


def test_simulate_on_a_name_a_path_and_a_scenario(reference: Simulation, tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(importlib.resources.files("pac.core.scenarios").joinpath("sim1.toml")
                    .read_text())
    by_name = pac.simulate("sim1", mc=MC, seed=SEED, duration=DURATION)
    by_path = pac.simulate(path, MC, SEED, DURATION)
    by_str_path = pac.simulate(str(path), mc=MC, seed=SEED, duration=DURATION)
    by_scenario = pac.simulate(scenario.load("sim1"), mc=MC, seed=SEED, duration=DURATION)
    for sim in (by_name, by_path, by_str_path, by_scenario):
        assert isinstance(sim, pac.Simulation)
        assert sim["posterior"].shape == (MC, 50, 4)
        assert_same_run(sim, reference)
        assert sim.summary["steps"] == 50 and sim.summary["mc"] == MC


def test_simulate_defaults_and_errors(write_scenario: Any) -> None:
    sim = pac.simulate(write_scenario({"duration": 1.0}), mc=2)
    assert sim["u"].shape == (2, 10) and sim.summary["seed"] == 0
    with pytest.raises(scenario.ScenarioError, match="unknown scenario 'nope'"):
        pac.simulate("nope")
    with pytest.raises(ValueError, match="at least one run"):
        pac.simulate("sim1", mc=0)


def test_import_pac_is_cheap() -> None:
    """Every role process imports pac first: only pac itself, nothing of numpy, scipy,
    matplotlib, pandas or pac's own layers, until a lazy attribute is used."""
    code = ("import sys; before = set(sys.modules); import pac; "
            "print(' '.join(sorted(set(sys.modules) - before)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == ["pac"]


def test_lazy_attributes() -> None:
    from pac.core.scenario import Scenario
    from pac.engine import figures
    from pac.engine.result import load

    assert pac.__version__ == importlib.metadata.version("pac")
    assert pac.figures is figures and pac.load is load and pac.Scenario is Scenario
    assert pac.simulate is engine.simulate and pac.load_scenario is scenario.load
    assert {"simulate", "load", "figures", "Simulation", "__version__"} <= set(dir(pac))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        pac.nothing  # noqa: B018
    from pac import wire  # a submodule is still imported as one, not taken for an attribute

    assert wire.__name__ == "pac.wire"


def test_repr_is_short(reference: Simulation) -> None:
    assert repr(reference) == ("Simulation(scenario='sim1', engine='inprocess', runs=3, "
                               "ticks=50, hypotheses=4)")


# --------------------------------------------------------------------------- data frames


def test_to_dataframe_against_the_arrays(reference: Simulation) -> None:
    df = reference.to_dataframe()
    post, t = reference["posterior"], reference["t"]
    M, S, H = post.shape
    hyps = scenario.load("sim1").hypotheses
    assert list(df.columns) == ["run", "k", "t", "hypothesis", "J", "C", "posterior"]
    assert len(df) == M * S * H
    assert list(df["hypothesis"].cat.categories) == [h.id for h in hyps]
    for m, k, i in [(0, 0, 0), (1, 7, 3), (2, 49, 1), (2, 13, 2)]:
        row = df[(df.run == m) & (df.k == k) & (df.hypothesis == hyps[i].id)]
        assert len(row) == 1
        r = row.iloc[0]
        assert (r.t, r.J, r.C, r.posterior) == (t[k], hyps[i].J, hyps[i].C, post[m, k, i])
    sums = df.groupby(["run", "k"])["posterior"].sum()
    assert len(sums) == M * S
    np.testing.assert_allclose(sums.to_numpy(), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(df["posterior"].to_numpy(), post.reshape(-1))


def test_ticks_dataframe_against_the_arrays(reference: Simulation) -> None:
    tk = reference.ticks_dataframe()
    M, S = reference["u"].shape
    assert list(tk.columns) == ["run", "k", "t", "z", "u", "u_desired", "heading_true",
                                "heading_estimate", "heading_command", "J_true"]
    assert len(tk) == M * S
    a = reference.arrays
    for m, k in [(0, 0), (1, 31), (2, 49)]:
        row = tk[(tk.run == m) & (tk.k == k)]
        assert len(row) == 1
        r = row.iloc[0]
        assert (r.t, r.z, r.u, r.u_desired) == (a["t"][k], a["z"][m, k], a["u"][m, k],
                                               a["u_desired"][m, k])
        assert (r.heading_true, r.heading_estimate, r.heading_command, r.J_true) == (
            a["x_true"][m, k, 0], a["x_hat"][m, k, 0], a["psi_cmd"][k], a["J_true"][k])
    np.testing.assert_array_equal(tk["u"].to_numpy().reshape(M, S), a["u"])


def test_frames_of_a_distributed_run_carry_alive_and_missed(
        distributed_like: Simulation) -> None:
    df = distributed_like.to_dataframe()
    assert list(df.columns)[-1] == "alive" and df["alive"].dtype == bool
    out = df[~df.alive]
    assert sorted(set(out.k)) == list(range(20, 30)) and set(out.hypothesis) == {"j2"}
    tk = distributed_like.ticks_dataframe()
    assert {"missed", "fallback", "latency_s"} <= set(tk.columns) and "applied_fid" not in tk
    assert tk.loc[tk.missed, "k"].tolist() == [25]
    assert len(tk) == distributed_like["u"].shape[1]


def test_frames_without_the_bank_in_the_summary(reference: Simulation) -> None:
    df = Simulation(reference.arrays, {}).to_dataframe()
    assert list(df["hypothesis"].cat.categories) == ["0", "1", "2", "3"]
    assert df["J"].isna().all() and df["C"].isna().all()


def test_without_pandas_the_error_names_the_extra(reference: Simulation,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    for build in (reference.to_dataframe, reference.ticks_dataframe):
        with pytest.raises(ImportError, match=r"pip install 'pac\[dataframes\]'"):
            build()


# --------------------------------------------------------------------------- save and load


def test_save_load_round_trip(reference: Simulation, tmp_path: Path) -> None:
    assert reference.save(tmp_path / "run") == tmp_path / "run"
    back = pac.load(tmp_path / "run")
    assert isinstance(back, Simulation)
    assert_same_run(back, reference)
    assert back.summary == reference.summary


def test_load_a_pac_simulate_directory(reference: Simulation, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["simulate", "sim1", "--mc", str(MC), "--seed", str(SEED), "--duration",
                 str(DURATION), "--out", str(out)]) == 0
    capsys.readouterr()
    back = pac.load(str(out))
    assert_same_run(back, reference)
    assert {k: v for k, v in back.summary.items() if k != "wall_s"} == {
        k: v for k, v in reference.summary.items() if k != "wall_s"}


def test_load_a_directory_shaped_like_pac_run(distributed_like: Simulation,
                                              tmp_path: Path, pd: ModuleType) -> None:
    outputs.write(tmp_path, distributed_like.arrays, distributed_like.summary)
    back = pac.load(tmp_path)
    assert_same_run(back, distributed_like)
    assert back["alive"].dtype == bool and back.summary["engine"] == "distributed"
    pd.testing.assert_frame_equal(back.to_dataframe(), distributed_like.to_dataframe())


def test_load_errors(reference: Simulation, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"no runs\.npz"):
        pac.load(tmp_path)
    np.savez(tmp_path / "runs.npz", **{k: v for k, v in reference.arrays.items() if k != "u"})
    with pytest.raises(ValueError, match=r"lacks \['u'\]"):
        pac.load(tmp_path)


# --------------------------------------------------------------------------- pac export


@pytest.fixture
def run_dir(distributed_like: Simulation, tmp_path: Path) -> Path:
    return distributed_like.save(tmp_path / "run")


def test_export_csv_reads_back_equal(run_dir: Path, distributed_like: Simulation,
                                     capsys: pytest.CaptureFixture[str], pd: ModuleType) -> None:
    assert main(["export", str(run_dir)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith(f"{run_dir / 'posterior.csv'}: {50 * 4} rows x 8 columns")
    got = pd.read_csv(run_dir / "posterior.csv")
    want = distributed_like.to_dataframe()
    pd.testing.assert_frame_equal(got, want.assign(hypothesis=want.hypothesis.astype(str)))
    pd.testing.assert_frame_equal(pd.read_csv(run_dir / "ticks.csv"),
                                  distributed_like.ticks_dataframe())


def test_export_parquet_reads_back_equal(run_dir: Path, distributed_like: Simulation,
                                         tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                         pd: ModuleType) -> None:
    out = tmp_path / "tables" / "new"
    assert main(["export", str(run_dir), "--format", "parquet", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["posterior.parquet", "ticks.parquet"]
    pd.testing.assert_frame_equal(pd.read_parquet(out / "posterior.parquet"),
                                  distributed_like.to_dataframe())
    pd.testing.assert_frame_equal(pd.read_parquet(out / "ticks.parquet"),
                                  distributed_like.ticks_dataframe())
    assert len(capsys.readouterr().out.splitlines()) == 2


def test_export_parquet_without_pyarrow_is_refused(run_dir: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    out = tmp_path / "none"
    assert main(["export", str(run_dir), "--format", "parquet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == (f"pac export: error: parquet export needs pyarrow: {frames.EXTRA}")
    assert not out.exists()


def test_export_without_pandas_is_refused(run_dir: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)
    assert main(["export", str(run_dir)]) == 2
    assert "csv export needs pandas: pip install 'pac[dataframes]'" in capsys.readouterr().err
    assert not (run_dir / "posterior.csv").exists()


def test_export_of_a_directory_without_runs_is_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(tmp_path)]) == 2
    assert "no runs.npz" in capsys.readouterr().err


def test_export_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["export", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--format" in text and "parquet" in text and "examples" in text
