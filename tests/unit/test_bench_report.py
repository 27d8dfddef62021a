"""bench/report.py, the helpers every benchmark script shares: markdown tables, the section of
docs/benchmarks.md a bench rewrites (the others kept byte for byte), machine info, percentiles,
ratios, per-call timing, and the section templates (bench/templates/*.md) against the sections
docs/benchmarks.md has.

References: the tables' expected text is written out here by hand (GitHub markdown: a header
row, a rule with ``---:`` for right-aligned columns, one row per line); percentiles are numpy's
(linear interpolation), computed by hand for 1..100.
"""

from __future__ import annotations

import math
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import report  # bench/report.py

DOC = """# Benchmarks

Intro text.

## First

one
| a | b |
|---|---|

## Second

two, old

### Sub of second

old numbers

## Third

three
"""


# --------------------------------------------------------------------------- tables


def test_compact_table_marks_right_aligned_columns_and_escapes_pipes() -> None:
    text = report.table(["step", "µs", "max |Δu|"], [["decode", "8.30", "a|b"], ["x", "1", ""]],
                        align="lrr")
    assert text == ("| step | µs | max \\|Δu\\| |\n"
                    "|---|---:|---:|\n"
                    "| decode | 8.30 | a\\|b |\n"
                    "| x | 1 |  |")


def test_padded_table_pads_to_the_widest_cell_header_included() -> None:
    text = report.table(["case", "wall"], [["warm", "75.6 ms"], ["a longer case", "1 s"]],
                        align="lr", padded=True)
    assert text.splitlines() == [
        "| case          | wall    |",
        "|---------------|---------|",
        "| warm          | 75.6 ms |",
        "| a longer case |     1 s |",
    ]


def test_padded_table_left_aligned_by_default() -> None:
    text = report.table(["n", "mode"], [["4", "lockstep"]], padded=True)
    assert text.splitlines()[2] == "| 4 | lockstep |"


def test_table_refuses_a_row_of_another_width() -> None:
    with pytest.raises(ValueError, match="2 cells"):
        report.table(["a", "b", "c"], [["1", "2"]])


def test_streamed_header_and_rows_are_the_table() -> None:
    """bench_attacks prints the header, then one row per case as it finishes."""
    cols, rows = ["#", "attack"], [["1", "flood"], ["–", "baseline"]]
    streamed = "\n".join([report.table_row(cols), report.table_rule(len(cols)),
                          *(report.table_row(r) for r in rows)])
    assert streamed == report.table(cols, rows)


# --------------------------------------------------------------------------- sections


def test_write_section_replaces_one_section_and_keeps_the_others(tmp_path: Path) -> None:
    path = tmp_path / "benchmarks.md"
    path.write_text(DOC)
    report.write_section(path, "## Second\n\ntwo, new\n\n### Sub\n\nnew numbers\n")
    text = path.read_text()
    before, after = DOC.split("## Second\n", 1)[0], "## Third" + DOC.split("## Third", 1)[1]
    assert text == before + "## Second\n\ntwo, new\n\n### Sub\n\nnew numbers\n\n" + after
    assert report.read_section(path, "## First") == "## First\n\none\n| a | b |\n|---|---|\n"
    assert "old numbers" not in text and "Sub of second" not in text


def test_write_section_last_section_and_append(tmp_path: Path) -> None:
    path = tmp_path / "benchmarks.md"
    path.write_text(DOC)
    report.write_section(path, "## Third\n\nthree, new\n")
    assert path.read_text() == DOC.replace("three\n", "three, new\n")
    report.write_section(path, "## Fourth\n\nfour\n")
    assert path.read_text() == DOC.replace("three\n", "three, new\n") + "\n## Fourth\n\nfour\n"


def test_write_section_into_a_new_file(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "benchmarks.md"
    report.write_section(path, "## Wire codec\n\nrows\n")
    assert path.read_text() == "# Benchmarks\n\n## Wire codec\n\nrows\n"


def test_write_section_needs_its_heading(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="heading"):
        report.write_section(tmp_path / "b.md", "### Not a section\n")


def test_read_section_of_a_missing_heading_or_file(tmp_path: Path) -> None:
    path = tmp_path / "benchmarks.md"
    assert report.read_section(path, "## First") is None
    path.write_text(DOC)
    assert report.read_section(path, "## Fifth") is None
    assert report.read_section(path, "## Sec") is None  # the whole heading line, not a prefix


# --------------------------------------------------------------------------- machine


def test_machine_info_has_the_keys_the_sections_list() -> None:
    info = report.machine_info()
    assert list(info) == ["nproc", "cpu", "machine", "python", "numpy", "eclipse-zenoh",
                          "msgpack", "msgspec", "blas", "OPENBLAS_CORETYPE",
                          "OPENBLAS_NUM_THREADS", "platform"]
    assert all(isinstance(v, str) and v for v in info.values())
    assert int(info["nproc"]) >= 1
    assert info["python"] == platform.python_version()
    assert info["numpy"] == np.__version__
    assert info["machine"] == platform.machine()
    assert re.fullmatch(r"\d+\.\d+.*", info["eclipse-zenoh"])  # a dependency of pac


def test_machine_list_and_line() -> None:
    info = {"nproc": "2", "cpu": "Xeon", "machine": "x86_64", "python": "3.11.7",
            "numpy": "2.4.6", "msgspec": "0.23.0"}
    assert report.machine_list(info, ["nproc", "cpu"]) == "- nproc: 2\n- cpu: Xeon"
    assert (report.machine_line(info, ["msgspec", "numpy"])
            == "x86_64, Python 3.11.7, msgspec 0.23.0, numpy 2.4.6")


def test_package_version_of_a_missing_package() -> None:
    assert report.package_version("no-such-package-pac-bench") == "not installed"


# --------------------------------------------------------------------------- numbers


def test_spread_and_percentile() -> None:
    s = report.spread(np.arange(1.0, 101.0))
    assert s == {"p50": 50.5, "p90": pytest.approx(90.1), "p99": pytest.approx(99.01),
                 "min": 1.0, "max": 100.0}
    empty = report.spread([])
    assert all(math.isnan(v) for v in empty.values())
    assert math.isnan(report.percentile(np.array([]), 50))


def test_ratio() -> None:
    assert report.ratio(6.0, 3.0) == 2.0
    assert math.isnan(report.ratio(1.0, 0.0))
    assert math.isnan(report.ratio(1.0, math.nan))


def test_durations_and_verdicts() -> None:
    assert report.us(178e-6) == "178 µs"
    assert report.ms(5.7e-3) == "5.70 ms"
    assert report.ms(0.1, digits=0) == "100 ms"
    assert report.us(None) == report.ms(math.nan) == ""
    assert report.verdict(True) == "**met**"
    assert report.verdict(False) == "**NOT met**"
    assert report.verdict(True, quick=True) == "n/a (--quick sizes)"


def test_per_call_is_the_best_mean_after_a_warm_up_call() -> None:
    calls = [0]
    ticks = iter([0.0, 8.0, 10.0, 14.0, 20.0, 30.0])  # repeats of 8, 4 and 10 time units

    def fn() -> None:
        calls[0] += 1

    assert report.per_call(fn, 4, repeats=3, clock=lambda: next(ticks)) == 1.0
    assert calls[0] == 1 + 3 * 4
    assert report.per_call(lambda: None, 10, repeats=1, clock=time.process_time) >= 0.0


# --------------------------------------------------------------------------- templates


def test_render_template_fills_every_placeholder() -> None:
    text = report.render_template("checks.md", calls=500, machine="x86_64, Python 3.11.7",
                                  table="| step |\n|---|")
    assert text.startswith("## Robustness checks\n")
    assert "Best of 5 × 500 calls" in text and "Machine: x86_64, Python 3.11.7." in text
    assert "$" not in text
    with pytest.raises(KeyError):
        report.render_template("checks.md", calls=500, machine="x86_64")


def _outline(text: str) -> list[str]:
    """The headings of a section, numbers and placeholders blanked."""
    return [re.sub(r"\$\{?\w+\}?|\d+", "#", ln) for ln in text.splitlines() if ln.startswith("#")]


@pytest.mark.parametrize("name", sorted(p.name for p in report.TEMPLATES.glob("*.md")
                                        if (p.read_text().startswith("## "))))
def test_template_has_the_headings_of_its_section_in_the_docs(name: str) -> None:
    """Each bench writes its section from its template: docs/benchmarks.md as committed (written by
    the benches) has the same section with the same headings."""
    template = (report.TEMPLATES / name).read_text()
    heading = template.splitlines()[0]
    section = report.read_section(report.DOCS / "benchmarks.md", heading)
    assert section is not None, f"docs/benchmarks.md has no {heading!r}"
    assert _outline(template) == _outline(section)


def test_publish_prints_and_writes_only_with_a_directory(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    section = "## Wire codec\n\n| a |\n|---|\n| 1 |\n"
    report.publish(section, None)
    assert section in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    report.publish(section, tmp_path)
    assert (tmp_path / "benchmarks.md").read_text() == "# Benchmarks\n\n" + section
    assert "wrote" in capsys.readouterr().out
