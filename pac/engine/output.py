"""The output contract of docs/architecture.md §6: ``summary.json`` and ``runs.npz`` in a
directory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Arrays every ``runs.npz`` holds (docs/architecture.md §6); a distributed run adds ``alive``.
REQUIRED_ARRAYS = (
    "t", "z", "u", "u_desired", "x_true", "x_hat", "posterior", "J_true", "psi_cmd",
    "Phi", "G", "Qd", "R", "Hm", "x0_hat", "P0", "floor", "gains",
)


def write(out_dir: str | Path, arrays: dict[str, NDArray[Any]], summary: dict[str, Any]) -> Path:
    """Write ``summary.json`` and ``runs.npz`` into ``out_dir`` (created if needed)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"arrays missing from the output contract: {missing}")
    payload: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
    np.savez_compressed(out / "runs.npz", **payload)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return out


def read(out_dir: str | Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Read back what :func:`write` wrote."""
    out = Path(out_dir)
    if not (out / "runs.npz").is_file():
        raise FileNotFoundError(f"{out}: no runs.npz (write one with `pac simulate --out {out}`)")
    with np.load(out / "runs.npz") as data:
        arrays = {k: data[k] for k in data.files}
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    return arrays, summary


def read_json(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    out: dict[str, Any] = json.loads(p.read_text()) if p.is_file() else {}
    return out
