"""The measuring half of bench_wire.py, bench_engine.py and bench_model_loop.py, run by
``baseline.side`` in a fresh interpreter whose ``pac`` is one tree's: the working tree's or an
earlier commit's.

    python bench/side.py wire N                              # per-call CPU seconds, JSON rows
    python bench/side.py engine CASE DURATION MC COMPARE N OUT.npz   # N wall times, JSON
    python bench/side.py lockstep SCENARIO DURATION SEED OUT_DIR     # `pac run --lockstep`
    python bench/side.py channels SCENARIO TICKS                     # observer CPU per tick
    python bench/side.py startup N TICKS REPEATS                     # offline sequences' CPU

It imports ``pac`` only by names that exist in every tree it measures (``pac.wire`` and its
messages; ``pac.scenario`` or ``pac.core.scenario``; ``pac.simulate`` or ``pac.engine.simulate``),
so that the same measurement runs on both sides.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

RUN = "bench0000000"
P = ((0.0123, 0.0045, 0.00061), (0.0045, 0.0311, 0.0072), (0.00061, 0.0072, 0.0904))
WIDS = tuple(f"j{i}" for i in range(1, 9))

# name -> keyword arguments of a typical message (sim1's sizes: 8 hypotheses)
MESSAGES: dict[str, dict[str, Any]] = {
    "Measurement": dict(run=RUN, k=12345, t=1234.5, z=1.25, u_applied=-0.5, psi_cmd=10.0),
    "Truth": dict(run=RUN, k=12345, t=1234.5, x=(1.2, 0.01, -0.003), J=2560.0),
    "WorkerReport": dict(run=RUN, k=12345, wid="j2", theta={"J": 2560.0, "C": 150.0},
                         loglik=-1.234, u=0.567, x=(1.2, 0.01, -0.003), P=P),
    "FusionControl": dict(run=RUN, k=12345, fid="a", u=0.567,
                          posterior={w: 0.25 for w in WIDS[:4]}, x=(1.2, 0.01, -0.003),
                          alive=WIDS[:4], missing=WIDS[4:], fallback=False, rejected=0),
    "FusionState": dict(run=RUN, k=12345, fid="a", x=(1.2, 0.01, -0.003), P=P,
                        posterior={w: 0.125 for w in WIDS}),
    "HeadingCommand": dict(psi_cmd=-10.0, run=RUN, t=3.0, k=30),
    "Probe": dict(run=RUN, n=3),
    "Ready": dict(run=RUN, n=3, role="fusion", id="a", heard=WIDS),
}
DECODER = {"Measurement": "decode_measurement", "Truth": "decode_truth",
           "WorkerReport": "decode_worker_report", "FusionControl": "decode_fusion_control",
           "FusionState": "decode_fusion_state", "HeadingCommand": "decode_heading_command",
           "Probe": "decode_probe", "Ready": "decode_ready"}
BOUNDED = ("Measurement", "WorkerReport", "FusionControl", "FusionState", "HeadingCommand")


def first_module(*names: str) -> ModuleType:
    """The first of ``names`` this tree has (modules moved between commits)."""
    for name in names:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError:
            continue
    raise ModuleNotFoundError(f"none of {names} in this tree")


def load_scenario(name: str, duration: float | None = None) -> Any:
    sc = first_module("pac.core.scenario", "pac.scenario").load(name)
    return sc if duration is None or math.isclose(sc.duration, duration) \
        else sc.with_duration(duration)


def fields(cls: Any) -> tuple[str, ...]:
    """The field names of a wire message class: a msgspec Struct's or a dataclass's."""
    struct = getattr(cls, "__struct_fields__", None)
    return tuple(struct) if struct is not None else tuple(f.name for f in dataclasses.fields(cls))


def cpu_per_call(fn: Callable[[], Any], n: int) -> float:
    """CPU seconds per call, the mean of n calls after one to warm up."""
    fn()
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n


def message_rows(wire: ModuleType, bounds: Any, name: str, kw: dict[str, Any], n: int
                 ) -> list[dict[str, Any]]:
    """The rows of one message type: CPU seconds per call of this tree's ``pac.wire`` and of
    plain msgpack (None where not measured), and the message's bytes (hex) to compare. A
    message with an ``epoch`` field (protocol v2) gets epoch 1."""
    import msgpack

    rows: list[dict[str, Any]] = []

    def row(step: str, fn: Callable[[], Any], plain: Callable[[], Any] | None = None,
            payload: bytes = b"") -> None:
        rows.append(dict(message=name, step=step, seconds=cpu_per_call(fn, n),
                         msgpack=None if plain is None else cpu_per_call(plain, n),
                         payload=payload.hex()))

    cls, dec = getattr(wire, name), getattr(wire, DECODER[name])
    if "epoch" in fields(cls):  # protocol v2: the plant start's epoch (docs/protocol.md §4.3)
        kw = kw | {"epoch": 1}
    if "theta" in fields(cls) and "J" in kw:  # protocol v3: Truth's θ by name
        kw = {k: v for k, v in kw.items() if k != "J"} | {"theta": {"J": kw["J"], "C": 150.0}}
    payload = cls(**kw).encode()
    assert dec(payload) == cls(**kw), name
    plain = msgpack.unpackb(payload)
    row("decode + validate", lambda: dec(payload, run=RUN), lambda: msgpack.unpackb(payload),
        payload)
    if name in BOUNDED:
        row("… with the scenario's bounds", lambda: dec(payload, run=RUN, bounds=bounds))
    if name == "WorkerReport":  # the general path: a foreign key order, a rejection
        other = msgpack.packb(dict(reversed(plain.items())))
        bad = msgpack.packb(plain | {"x": [0.0, math.nan, 0.0]})
        row("decode, keys in another order", lambda: dec(other), lambda: msgpack.unpackb(other))
        row("reject (NaN in x)", lambda: wire.try_decode(dec, bad))
    row("build + encode", lambda: cls(**kw).encode(), lambda: msgpack.packb(plain))
    return rows


def wire_rows(n: int) -> list[dict[str, Any]]:
    """The rows of every message type (``message_rows``) with this tree's ``pac.wire``."""
    from pac import wire

    bounds = wire.Bounds.for_scenario(load_scenario("sim1"))
    return [row for name, kw in MESSAGES.items()
            for row in message_rows(wire, bounds, name, kw, n)]


def engine_times(case: str, duration: float, mc: int, compare: bool, n: int,
                 out: str) -> list[float]:
    """Wall seconds of n warm calls of this tree's ``simulate`` on ``case``; the arrays of the
    first call go to ``out`` (npz) for the caller to compare."""
    import numpy as np

    simulate = first_module("pac.engine.simulate", "pac.simulate").simulate
    sc = load_scenario(case, duration)
    first = simulate(sc, mc=mc, seed=0, compare=compare)
    np.savez(out, **first.arrays)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        simulate(sc, mc=mc, seed=0, compare=compare)
        times.append(time.perf_counter() - t0)
    return times


def lockstep_rate(spec: str, duration: float, seed: int, out: str) -> dict[str, float]:
    """One fault-free lockstep run of this tree's distributed loop (``pac.deploy.run``):
    ticks/s from the plant record's ``published_monotonic`` (startup excluded, as
    bench_loop.py measures it), missed ticks, and the largest difference from this tree's
    engine with the same seed in z, u, x_hat and the posterior."""
    from pathlib import Path

    import numpy as np

    from pac.bus import free_tcp_port
    from pac.deploy.run import RunConfig, run

    simulate = first_module("pac.engine.simulate", "pac.simulate").simulate
    sc = load_scenario(spec, duration)
    cfg = RunConfig(scenario=sc, out=Path(out), speed=None, seed=seed,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    sim = run(cfg, timeout=600.0)
    pub = sim["published_monotonic"]
    ref = simulate(sc, mc=1, seed=seed, compare=False)
    diff = max(float(np.max(np.abs(sim[k] - ref[k]))) for k in ("z", "u", "x_hat", "posterior"))
    return {"ticks": len(pub), "ticks_per_s": (len(pub) - 1) / float(pub[-1] - pub[0]),
            "missed": int(sim.summary["loop"]["missed_ticks"]), "engine_diff": diff,
            "n": len(sc.x0_hat)}


def channel_tick(spec: str, ticks: int) -> dict[str, float]:
    """CPU seconds per tick of this tree's ``LoopChannels`` (what ``pac record`` and ``pac
    foxglove`` do with every sample) over a synthetic lockstep loop of scenario ``spec``'s
    sizes, built with this tree's ``pac.wire``: per tick a measurement, the truth, a report
    per hypothesis and two replicas' controls. The channels are told the scenario's model
    where this tree's take one (``model=``), the best of 3 passes."""
    import inspect

    from pac import wire
    from pac.observe.foxglove import LoopChannels

    sc = load_scenario(spec)
    n, ids, v = len(sc.x0_hat), sc.hypothesis_ids, wire.DEFAULT_VEHICLE
    names = getattr(sc.model, "parameters", ("J", "C"))
    eye = tuple(tuple(float(i == j) for j in range(n)) for i in range(n))
    post = dict.fromkeys(ids, 1.0 / len(ids))
    samples: list[tuple[str, bytes]] = []
    for k in range(ticks):
        samples.append((wire.measurement_key(v), wire.Measurement(
            run=RUN, epoch=1, k=k, t=0.1 * k, z=0.5, u_applied=0.1, psi_cmd=10.0).encode()))
        samples.append((wire.truth_key(v), wire.Truth(
            run=RUN, epoch=1, k=k, t=0.1 * k, x=(0.5,) * n,
            theta=dict(zip(names, sc.hypotheses[0].theta, strict=True))).encode()))
        for h in sc.hypotheses:
            samples.append((wire.worker_report_key(v, h.id), wire.WorkerReport(
                run=RUN, epoch=1, k=k, wid=h.id,
                theta=dict(zip(names, h.theta, strict=True)), loglik=-1.0, u=0.1,
                x=(0.5,) * n, P=eye).encode()))
        for fid in ("a", "b"):
            samples.append((wire.fusion_control_key(v, fid), wire.FusionControl(
                run=RUN, epoch=1, k=k, fid=fid, u=0.1, posterior=post, x=(0.5,) * n,
                alive=tuple(ids), missing=(), fallback=False, rejected=0).encode()))
    told = "model" in inspect.signature(LoopChannels).parameters
    best = math.inf
    for _ in range(3):
        ch = LoopChannels(v, model=sc.model) if told else LoopChannels(v)
        t0 = time.process_time()
        for i, (key, payload) in enumerate(samples):
            ch.on_sample(i, key, payload)
        best = min(best, (time.process_time() - t0) / ticks)
    return {"seconds_per_tick": best, "samples_per_tick": len(samples) / ticks}


def startup(n: int, ticks: int, repeats: int) -> dict[str, float]:
    """CPU seconds (best of ``repeats``) of what a bank of ``n`` hypotheses (a J × C grid of
    sim1, ``bench_bank.grid_scenario``) over ``ticks`` costs at start-up in this tree: a fusion
    replica's ``ReportCheck``, one worker's offline sequences and filter, and a replica's
    first tick: the n reports of tick 0 checked (the offline rules and the chain)."""
    import tempfile
    from pathlib import Path

    from bench_bank import grid_scenario

    from pac import wire
    from pac.core import bank
    from pac.fusion.plausibility import Chains, ReportCheck
    from pac.workers.hypothesis import HypothesisFilter

    sc = grid_scenario(n, ticks, Path(tempfile.mkdtemp(prefix="pac_bench_")))
    names = sc.model.parameters
    best = {"check_s": math.inf, "worker_s": math.inf, "first_tick_s": math.inf}
    m = wire.Measurement(run=RUN, epoch=1, k=0, t=0.0, z=0.3, u_applied=0.0,
                         psi_cmd=float(sc.psi_cmd()[0]))
    reports = []
    for i, h in enumerate(sc.hypotheses):
        f = HypothesisFilter(sc, h, bank.hypothesis_sequences(sc, only=i)[0])
        out = f.step(0, m.z, m.u_applied, m.psi_cmd)
        reports.append(wire.WorkerReport(run=RUN, epoch=1, k=0, wid=h.id,
                                         theta=dict(zip(names, h.theta, strict=True)),
                                         loglik=out.loglik, u=out.u, x=out.x, P=out.P))
    for _ in range(repeats):
        t0 = time.process_time()
        check = ReportCheck(sc)
        best["check_s"] = min(best["check_s"], time.process_time() - t0)
        t0 = time.process_time()
        HypothesisFilter(sc, sc.hypotheses[-1], bank.hypothesis_sequences(sc, only=n - 1)[0])
        best["worker_s"] = min(best["worker_s"], time.process_time() - t0)
        chains = Chains(check, sc.hypothesis_ids)
        t0 = time.process_time()
        for rep in reports:
            why = check.problem(rep, m.psi_cmd) or chains.verify(rep, m, None)
            assert why is None, why
        best["first_tick_s"] = min(best["first_tick_s"], time.process_time() - t0)
    return best


def main(argv: list[str]) -> int:
    if argv[:1] == ["wire"]:
        result: Any = wire_rows(int(argv[1]))
    elif argv[:1] == ["engine"]:
        case, duration, mc, compare, n, out = argv[1:]
        result = engine_times(case, float(duration), int(mc), compare == "True", int(n), out)
    elif argv[:1] == ["lockstep"]:
        spec, duration, seed, out = argv[1:]
        result = lockstep_rate(spec, float(duration), int(seed), out)
    elif argv[:1] == ["channels"]:
        spec, ticks = argv[1:]
        result = channel_tick(spec, int(ticks))
    elif argv[:1] == ["startup"]:
        n, ticks, repeats = argv[1:]
        result = startup(int(n), int(ticks), int(repeats))
    else:
        raise SystemExit(f"side.py: unknown measurement {argv!r} (wire N | engine ... | "
                         "lockstep ... | channels ... | startup ...)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
