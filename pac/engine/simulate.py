"""The in-process engine's entry: :func:`simulate` runs a scenario's Monte Carlo runs, the fixed
bank's closed loops (:mod:`pac.engine.loops`) or a moving bank's (:mod:`pac.engine.moving_bank`),
after refusing a run that cannot fit in memory; the arrays and summary of docs/architecture.md §6.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Final

from pac.core import scenario
from pac.core.scenario import Scenario
from pac.engine import moving_bank
from pac.engine.loops import ProgressFn, closed_loops, command_reference, lq_cost
from pac.engine.result import Simulation
from pac.engine.summary import summarize


def simulate(
    sc: Scenario | str | Path,
    mc: int = 100,
    seed: int = 0,
    duration: float | None = None,
    *,
    compare: bool = True,
    progress: ProgressFn | None = None,
) -> Simulation:
    """Run ``mc`` Monte Carlo runs of the scenario (a :class:`Scenario`, a built-in name such
    as ``"sim1"`` or a TOML path), over another ``duration`` [s] if given
    (:meth:`Scenario.with_duration`); returns the arrays and summary of §6."""
    if mc < 1:
        raise ValueError(f"mc = {mc!r}: need at least one run")
    if not isinstance(sc, Scenario):
        sc = scenario.load(sc, duration)
    elif duration is not None:
        sc = sc.with_duration(duration)
    check_memory(sc, mc)
    if sc.bank.moving:
        return moving_bank.simulate(sc, mc, seed, compare=compare, progress=progress)
    started = time.perf_counter()
    arrays, loops = closed_loops(sc, mc, seed, compare=compare, progress=progress)
    costs = {name: lq_cost(sc, *loop, command_reference(sc)) for name, loop in loops.items()}
    wall = time.perf_counter() - started
    return Simulation(arrays, summarize(sc, arrays, engine="inprocess", mc=mc, seed=seed,
                                         wall_s=wall, costs=costs))


#: The engine's peak memory per Monte Carlo run, tick and (hypothesis + this) [bytes]: a
#: tracemalloc peak of sim1 with the comparison is 400-540 B per run and tick with 2 or 4
#: hypotheses and 670 B with 16 (bench/bench_files.py prints it).
ENGINE_BYTES_PER_SLOT: Final = 20
ENGINE_SLOTS_PER_TICK: Final = 18


def memory_estimate(sc: Scenario, mc: int) -> int:
    """The engine's peak memory for ``mc`` runs of ``sc`` [bytes]: ENGINE_BYTES_PER_SLOT ×
    mc × ticks × (hypotheses + ENGINE_SLOTS_PER_TICK)."""
    H = len(sc.hypotheses)
    return ENGINE_BYTES_PER_SLOT * mc * sc.steps * (H + ENGINE_SLOTS_PER_TICK)


def available_memory() -> int | None:
    """The memory the machine can give a new allocation [bytes] (``MemAvailable`` of
    /proc/meminfo); None where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(sc: Scenario, mc: int, available: int | None = None) -> None:
    """Refuse, before any array is allocated, a run whose :func:`memory_estimate` exceeds
    the memory ``available`` (default :func:`available_memory`): ValueError naming mc, the
    ticks, the hypotheses and how much it would take."""
    free = available_memory() if available is None else available
    need = memory_estimate(sc, mc)
    if free is not None and need > free:
        raise ValueError(
            f"mc = {mc}: {mc} runs x {sc.steps} ticks x {len(sc.hypotheses)} hypotheses "
            f"would take about {need / 1e9:.3g} GB; {free / 1e9:.3g} GB is available (fewer "
            f"runs with --mc, or a shorter --duration)")
