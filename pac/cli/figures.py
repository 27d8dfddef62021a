"""Draw the paper's figures 2-11 as PNG from SOURCE: a run directory written by `pac simulate`,
`pac run` or `pac demo` (it holds runs.npz and summary.json, docs/architecture.md §6), or an
MCAP recording made by `pac record`.

A run with one stretch of constant true J is Simulation I and gets figures 2-6; a run in
which J changes is Simulation II and gets figures 7-11 (choose with --which):

  fig02 / fig08  desired vs. adaptive control signal (run 0, and the mean over runs)
  fig03 / fig09  error between desired and adaptive control (mean and rms over runs)
  fig04 / fig07  model selection: mean posterior of each hypothesis of J vs. time
  fig05 / fig10  orientation: actual vs. adaptive estimate (run 0) and the heading command
  fig06 / fig11  orientation mean square error, eq. (10), over the Monte Carlo runs

Control and model-selection figures carry zooms on the start of each stretch of constant J
(the identification transient: until the true hypothesis's mean posterior reaches 0.9, plus
a margin); a later change of J is a dotted line. A distributed run's `alive` mask is shaded
on the model-selection figure.

examples:
  pac simulate sim2 --mc 100 --out out/sim2 && pac figures out/sim2
  pac figures out/sim1 --out out/sim1/png
  pac figures out/sim2 --which all
  pac figures loop.mcap --run r1                 # one run of a recording that holds several
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from numpy.typing import NDArray

from pac.cli.args import CliError
from pac.engine import outputs

WHICH = ("auto", "sim1", "sim2", "all")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="SOURCE",
                   help="a run directory (runs.npz and summary.json) or an MCAP recording "
                        "(`pac record`)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="where to write the PNG files, created if needed (default: the run "
                        "directory itself, or the recording's path without .mcap)")
    p.add_argument("--which", choices=WHICH, default="auto",
                   help="numbering: sim1 = figs 2-6, sim2 = figs 7-11, all = both, "
                        "auto = by the number of truth segments (default)")
    p.add_argument("--run", default=None, metavar="RUN_ID",
                   help="the run to draw from an MCAP recording (needed when it holds several)")
    p.add_argument("--run-model-code", action="store_true",
                   help="an MCAP recording of a model from a file carries that file: load it, "
                        "running its code (only for a recording whose source you trust)")


def load_source(source: str | Path, run: str | None = None, run_model_code: bool = False
                ) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The arrays and summary behind the figures: a run directory, or run ``run`` of an MCAP
    recording made by ``pac record`` (:func:`pac.observe.recording.recording_to_arrays`)."""
    from pac.observe import recording

    if Path(source).is_file() and recording.is_recording(source):
        return recording.recording_to_arrays(source, run=run, run_model_code=run_model_code)
    if run is not None:
        raise CliError(f"--run {run}: {source} is a run directory, not an MCAP recording")
    return outputs.read(source)


def run(args: argparse.Namespace) -> int:
    from pac.engine.figures import write_figures  # matplotlib only when drawing

    arrays, summary = load_source(args.source, args.run, args.run_model_code)
    out_dir = args.out if args.out is not None else (
        Path(args.source).with_suffix("") if Path(args.source).is_file() else args.source)
    for path in write_figures(arrays, summary, out_dir, which=args.which):
        print(path)
    return 0
