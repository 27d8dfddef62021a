"""A pytest plugin for ``bench_suite.py --cpu``: the CPU time of each test and of each pytest
process's whole session (its own and its reaped children's), one file per process in the
directory ``PAC_CPU_PROBE_DIR``. A worker's session less its tests is what it spent
collecting and starting: every xdist worker imports every test module.

Lines: ``<cpu s> <wall s> <node id>`` per test, then ``<cpu s> session``.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest


def cpu_s() -> float:
    """CPU time of this process and of its reaped children [s]."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


_START = cpu_s()
#: Open for the whole session, closed at its end (pytest_sessionfinish).
_OUT = open(Path(os.environ["PAC_CPU_PROBE_DIR"]) / f"{os.getpid()}.txt", "w")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: Any) -> Iterator[None]:
    cpu0, wall0 = cpu_s(), time.perf_counter()
    yield
    _OUT.write(f"{cpu_s() - cpu0:.3f} {time.perf_counter() - wall0:.3f} {item.nodeid}\n")


def pytest_sessionfinish(session: pytest.Session) -> None:
    _OUT.write(f"{cpu_s() - _START:.3f} session\n")
    _OUT.close()
