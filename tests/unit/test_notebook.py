"""docs/notebook.ipynb runs: executed top to bottom in a real Jupyter kernel of this virtualenv
(ipykernel on the Python running the tests, started and shut down by nbclient), every code cell
without an error, within a bounded time, and with the outputs it is there to show: the data
frames as tables, the posterior plot and the paper's figure as images."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import nbclient
import nbformat
import pytest

NOTEBOOK = Path(__file__).resolve().parents[2] / "docs" / "notebook.ipynb"
CELL_TIMEOUT_S = 60
TOTAL_BUDGET_S = 60  # its cells take a few seconds; the rest is the kernel starting


def outputs_of(nb: Any, first_line: str) -> list[Any]:
    """The outputs of the code cell that starts with ``first_line``."""
    (cell,) = [c for c in nb.cells if c.cell_type == "code" and c.source.startswith(first_line)]
    return list(cell.outputs)


def mime_types(outputs: list[Any]) -> set[str]:
    return {m for o in outputs for m in o.get("data", {})}


@pytest.mark.slow  # a kernel start and pandas + matplotlib imports: ~10 s
def test_the_notebook_runs_and_shows_its_outputs(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # A kernel spec of our own, on this interpreter: not whatever "python3" the machine has
    spec = tmp_path / "jupyter" / "kernels" / "pac-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "pac (tests)", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("JUPYTER_PLATFORM_DIRS", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    started = time.monotonic()
    nbclient.NotebookClient(nb, kernel_name="pac-test", timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    took = time.monotonic() - started
    assert took < TOTAL_BUDGET_S, f"the notebook took {took:.1f} s"

    code = [c for c in nb.cells if c.cell_type == "code"]
    assert len(code) >= 6
    for cell in code:
        assert cell.execution_count is not None, cell.source
        assert not [o for o in cell.outputs if o.output_type == "error"], cell.source
    assert "sim1" in outputs_of(nb, "import pac")[0]["data"]["text/plain"]
    for first_line in ("df = sim.to_dataframe()", "ticks = sim.ticks_dataframe()"):
        assert "text/html" in mime_types(outputs_of(nb, first_line)), first_line
    for first_line in ("mean = df.groupby", "pac.figures.model_selection(sim)",
                       "pac.figures.orientation(sim)"):
        assert "image/png" in mime_types(outputs_of(nb, first_line)), first_line
    loaded = outputs_of(nb, "import tempfile")[0]["data"]["text/plain"]
    assert loaded == ("Simulation(scenario='sim1', engine='inprocess', runs=20, ticks=600, "
                      "hypotheses=4)")
