"""Shared by the benchmark scripts: the machine they ran on, per-call timing, percentiles and
ratios, markdown tables, the templates of their sections (``bench/templates/*.md``) and writing
one "## ..." section of ``docs/benchmarks.md`` while keeping every other section."""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import os
import platform
import string
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
DOCS = ROOT / "docs"  # a full run writes DOCS / "benchmarks.md" (and DOCS / "figures")
TEMPLATES = BENCH / "templates"
#: The packages whose versions machine_info reports, by their distribution names.
PACKAGES = ("numpy", "eclipse-zenoh", "msgpack", "msgspec")


# --------------------------------------------------------------------------- machine


def parser(doc: str | None) -> argparse.ArgumentParser:
    """The command line every micro-bench shares: ``--quick`` (fewer calls; print only) and
    ``--out-dir`` (where its section of benchmarks.md goes)."""
    ap = argparse.ArgumentParser(description=(doc or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls; print only")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="write the section into DIR/benchmarks.md (default: docs/ for a full "
                         "run; nothing with --quick)")
    return ap


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def package_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def blas() -> str:
    """numpy's BLAS (name, version, OpenBLAS build) and its thread pools if threadpoolctl is
    installed."""
    text = "unknown"
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg["Build Dependencies"]["blas"]
        text = f"{b.get('name')} {b.get('version')}"
        if b.get("openblas configuration"):
            text += f" ({b['openblas configuration']})"
    except Exception:  # older numpy: no mode="dicts"
        pass
    try:
        import threadpoolctl

        text += "; threadpoolctl: " + ", ".join(
            f"{p.get('internal_api')} {p.get('version')} {p.get('num_threads')} threads"
            for p in threadpoolctl.threadpool_info())
    except ImportError:
        text += "; threadpoolctl not installed"
    return text


def machine_info() -> dict[str, str]:
    """What the numbers were measured on, in the order the sections list it: the cores this
    process may run on, the CPU, the interpreter and the packages of PACKAGES, numpy's BLAS and
    the OpenBLAS environment, the OS."""
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "nproc": str(nproc),
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        **{name: package_version(name) for name in PACKAGES},
        "blas": blas(),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "(unset)"),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "(unset)"),
        "platform": platform.platform(),
    }


def machine_list(info: dict[str, str], keys: Sequence[str]) -> str:
    """``- key: value`` lines of the chosen keys (a section's "### Machine")."""
    return "\n".join(f"- {k}: {info[k]}" for k in keys)


def machine_line(info: dict[str, str], packages: Sequence[str]) -> str:
    """One line: the architecture, Python, the packages' versions ("Machine: ..." of a short
    section)."""
    return ", ".join([info["machine"], f"Python {info['python']}",
                      *(f"{p} {info[p]}" for p in packages)])


def load1() -> float:
    """The 1-minute load average (the machine is shared: the sections report it)."""
    return os.getloadavg()[0]


# --------------------------------------------------------------------------- timing


def per_call(fn: Callable[[], Any], n: int, repeats: int = 5,
             clock: Callable[[], float] = time.perf_counter) -> float:
    """Seconds per call: the best over ``repeats`` of the mean of ``n`` calls, after one call
    to warm up. ``clock=time.process_time`` counts this process's CPU (all threads) instead of
    wall time, which other processes on a shared machine disturb less."""
    fn()
    best = math.inf
    for _ in range(repeats):
        t0 = clock()
        for _ in range(n):
            fn()
        best = min(best, (clock() - t0) / n)
    return best


# --------------------------------------------------------------------------- statistics


def percentile(a: ArrayLike, q: float) -> float:
    """The q-th percentile, nan for an empty sample."""
    x = np.asarray(a, dtype=float)
    return float(np.percentile(x, q)) if x.size else math.nan


def spread(a: ArrayLike) -> dict[str, float]:
    """p50, p90, p99, min and max of a sample (nan for an empty one)."""
    x = np.asarray(a, dtype=float)
    out = {f"p{q}": percentile(x, q) for q in (50, 90, 99)}
    out["min"] = float(x.min()) if x.size else math.nan
    out["max"] = float(x.max()) if x.size else math.nan
    return out


def ratio(num: float, den: float) -> float:
    """num / den, nan where it has no value (a zero or non-finite denominator)."""
    return num / den if den != 0 and math.isfinite(den) else math.nan


# --------------------------------------------------------------------------- text


def us(seconds: float | None) -> str:
    """``"178 µs"``; empty for None or a non-finite value."""
    return "" if seconds is None or not math.isfinite(seconds) else f"{seconds * 1e6:.0f} µs"


def ms(seconds: float | None, digits: int = 2) -> str:
    """``"5.70 ms"``; empty for None or a non-finite value."""
    return ("" if seconds is None or not math.isfinite(seconds)
            else f"{seconds * 1e3:.{digits}f} ms")


def verdict(ok: bool, quick: bool = False) -> str:
    """A target's verdict; none for the tiny sizes of a --quick run."""
    if quick:
        return "n/a (--quick sizes)"
    return "**met**" if ok else "**NOT met**"


def _cells(cells: Sequence[str]) -> list[str]:
    return [str(c).replace("|", "\\|") for c in cells]


def table_row(cells: Sequence[str], widths: Sequence[int] | None = None,
              align: str = "") -> str:
    """One markdown table row; ``|`` in a cell is escaped. With ``widths`` the cells are padded
    (``align``: one letter per column, "r" right-justifies, anything else left)."""
    cs = _cells(cells)
    if widths is not None:
        cs = [c.rjust(w) if align[i:i + 1] == "r" else c.ljust(w)
              for i, (c, w) in enumerate(zip(cs, widths, strict=True))]
    return "| " + " | ".join(cs) + " |"


def table_rule(n: int, align: str = "", widths: Sequence[int] | None = None) -> str:
    """The line under the header: ``|---|---:|`` (right-aligned columns marked), or with
    ``widths`` plain dashes as wide as the padded columns."""
    if widths is not None:
        return "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "|" + "|".join("---:" if align[i:i + 1] == "r" else "---" for i in range(n)) + "|"


def table(headers: Sequence[str], rows: Iterable[Sequence[str]], align: str = "",
          padded: bool = False) -> str:
    """A markdown table. ``align``: one letter per column, "r" for right-aligned (default
    left). ``padded``: every column padded to its widest cell (readable as plain text), else
    the cells as they are with the alignment in the rule line."""
    body = [list(r) for r in rows]
    for r in body:
        if len(r) != len(headers):
            raise ValueError(f"row {r!r} has {len(r)} cells, the header {len(headers)}")
    if not padded:
        return "\n".join([table_row(headers), table_rule(len(headers), align),
                          *(table_row(r) for r in body)])
    escaped = [_cells(r) for r in [list(headers), *body]]
    widths = [max(len(r[i]) for r in escaped) for i in range(len(headers))]
    return "\n".join([table_row(headers, widths), table_rule(len(headers), widths=widths),
                      *(table_row(r, widths, align) for r in body)])


# --------------------------------------------------------------------------- sections


def render_template(name: str, **values: object) -> str:
    """``bench/templates/<name>`` with its ``$placeholders`` filled in (:class:`string.Template`;
    a placeholder without a value is an error)."""
    return string.Template((TEMPLATES / name).read_text()).substitute(values)


def _bounds(lines: list[str], heading: str) -> tuple[int, int] | None:
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == heading), None)
    if start is None:
        return None
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")),
               len(lines))
    return start, end


def read_section(path: Path, heading: str) -> str | None:
    """The section of ``path`` that starts at the line ``heading`` (up to the next ``## ``),
    None if there is none."""
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    b = _bounds(lines, heading)
    return None if b is None else "".join(lines[b[0]:b[1]]).rstrip("\n") + "\n"


def write_section(path: Path, section: str) -> None:
    """Replace (or append) the section whose heading is the first line of ``section`` (a
    ``## `` line), keeping every other section of the file."""
    heading = section.split("\n", 1)[0].rstrip()
    if not heading.startswith("## "):
        raise ValueError(f"a section starts with its '## ' heading, not {heading!r}")
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    lines = text.splitlines(keepends=True)
    b = _bounds(lines, heading)
    if b is None:
        new = text.rstrip("\n") + "\n\n" + section.rstrip("\n") + "\n"
    else:
        tail = "".join(lines[b[1]:])
        new = "".join(lines[:b[0]]) + section.rstrip("\n") + "\n" + ("\n" + tail if tail else "")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(new)


def publish(section: str, out_dir: Path | None) -> None:
    """Print ``section``; with ``out_dir``, also write it into ``out_dir/benchmarks.md``."""
    print(section)
    if out_dir is not None:
        write_section(out_dir / "benchmarks.md", section)
        print(f"wrote {out_dir / 'benchmarks.md'}")
