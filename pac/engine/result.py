"""The result of a run, in memory: the arrays (``runs.npz``) and summary (``summary.json``) of
docs/architecture.md §6, whoever produced them (``pac simulate``, ``pac run``), with what a
Python or Jupyter user does with them: index the arrays, build data frames, save, load.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from numpy.typing import NDArray

from pac.engine import outputs

if TYPE_CHECKING:
    import pandas as pd


@dataclass(eq=False)
class Simulation:
    """Arrays of docs/architecture.md §6 (``runs.npz``) and the summary (``summary.json``)."""

    arrays: dict[str, NDArray[Any]]
    summary: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, key: str) -> NDArray[Any]:
        return self.arrays[key]

    def __repr__(self) -> str:
        s = self.summary
        post = self.arrays.get("posterior")
        M, S, H = post.shape if post is not None and post.ndim == 3 else (None, None, None)
        return (f"Simulation(scenario={s.get('scenario')!r}, engine={s.get('engine')!r}, "
                f"runs={M}, ticks={S}, hypotheses={H})")

    def to_dataframe(self) -> pd.DataFrame:
        """One row per (run, tick, hypothesis): run, k, t, hypothesis, J, C, posterior
        (:func:`pac.engine.frames.posterior_frame`). Needs pandas (``pac[dataframes]``)."""
        from pac.engine import frames

        return frames.posterior_frame(self.arrays, self.summary)

    def ticks_dataframe(self) -> pd.DataFrame:
        """One row per (run, tick): run, k, t, z, u, u_desired, heading_true, heading_estimate,
        heading_command, J_true (:func:`pac.engine.frames.ticks_frame`). Needs pandas."""
        from pac.engine import frames

        return frames.ticks_frame(self.arrays)

    def save(self, out_dir: str | Path) -> Path:
        """Write the run directory: ``summary.json`` and ``runs.npz`` (what :func:`load`,
        ``pac figures`` and ``pac export`` read)."""
        return outputs.write(out_dir, self.arrays, self.summary)


def load(run_dir: str | Path) -> Simulation:
    """The run in a directory written by ``pac simulate``, ``pac run`` or
    :meth:`Simulation.save`; every array it holds, a distributed run's ``alive`` among them."""
    arrays, summary = outputs.read(run_dir)
    missing = [k for k in outputs.REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"{run_dir}: runs.npz lacks {missing} (docs/architecture.md §6)")
    return Simulation(arrays, summary)
