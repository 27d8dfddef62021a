"""Cost of the wire codec per message: pac.wire (msgspec) against the Python codec it replaced.

    .venv/bin/python bench/bench_wire.py          # writes "## Wire codec" of docs/benchmarks.md
    .venv/bin/python bench/bench_wire.py --quick  # fewer calls, prints only

For each message type: decode + validate (``decode_<message>(payload, run=...)``, and with the
scenario's ``wire.Bounds`` for the messages the services check), and build + encode (the
constructor, which validates, then ``encode()``). The baseline is ``bench/wire_baseline.py``,
a copy of the previous codec, timed in the same process on the same messages; plain
``msgpack.unpackb`` / ``packb`` (no validation at all) is shown for scale. Best of 5 repeats
of N calls.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import numpy as np
import wire_baseline as old  # bench/ is on sys.path when run as a script
from docsection import replace_section

from pac import wire
from pac.core import scenario

HEADING = "## Wire codec"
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


def best_us(fn: Callable[[], Any], n: int, repeats: int = 5) -> float:
    """Best CPU time per call of this process (a shared machine's other load left out)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def message_rows(name: str, kw: dict[str, Any], n: int, b: wire.Bounds, ob: old.Bounds
                 ) -> list[tuple[str, str, float, float, float]]:
    """The rows of one message type."""
    new_cls, old_cls = getattr(wire, name), getattr(old, name)
    payload = new_cls(**kw).encode()
    assert payload == old_cls(**kw).encode(), name  # same bytes
    new_dec, old_dec = getattr(wire, DECODER[name]), getattr(old, DECODER[name])
    assert new_dec(payload) == new_cls(**kw)
    plain = msgpack.unpackb(payload)
    rows = [(name, "decode + validate", best_us(lambda: old_dec(payload, run=RUN), n),
             best_us(lambda: new_dec(payload, run=RUN), n),
             best_us(lambda: msgpack.unpackb(payload), n))]
    if name in BOUNDED:
        rows.append((name, "… with the scenario's bounds",
                     best_us(lambda: old_dec(payload, run=RUN, bounds=ob), n),
                     best_us(lambda: new_dec(payload, run=RUN, bounds=b), n), math.nan))
    if name == "WorkerReport":  # the general path: a foreign key order, a rejection
        other = msgpack.packb(dict(reversed(plain.items())))
        bad = msgpack.packb(plain | {"x": [0.0, math.nan, 0.0]})
        rows.append((name, "decode, keys in another order", best_us(lambda: old_dec(other), n),
                     best_us(lambda: new_dec(other), n),
                     best_us(lambda: msgpack.unpackb(other), n)))
        rows.append((name, "reject (NaN in x)", best_us(lambda: old.try_decode(old_dec, bad), n),
                     best_us(lambda: wire.try_decode(new_dec, bad), n), math.nan))
    rows.append((name, "build + encode", best_us(lambda: old_cls(**kw).encode(), n),
                 best_us(lambda: new_cls(**kw).encode(), n),
                 best_us(lambda: msgpack.packb(plain), n)))
    return rows


def measure(n: int) -> list[tuple[str, str, float, float, float]]:
    """(message, step, µs before, µs now, µs of plain msgpack)."""
    sc = scenario.load("sim1")
    b, ob = wire.Bounds.for_scenario(sc), old.Bounds.for_scenario(sc)
    return [row for name, kw in MESSAGES.items() for row in message_rows(name, kw, n, b, ob)]


def render(rows: list[tuple[str, str, float, float, float]], n: int) -> str:
    lines = [HEADING, "",
             "`bench/bench_wire.py`: the codec of `pac.wire` per message, in one process, "
             "nothing on the wire. *Before* is the previous pure-Python codec "
             "(`bench/wire_baseline.py`: msgpack, then a validator per field), *now* is "
             "msgspec's typed decoding into one wire struct per message (types, ranges and "
             "lengths checked in C), then the rules a type cannot say (P symmetric, a posterior "
             "summing to 1, distinct ids; id syntax by a set of the ids seen before, a regex "
             "only for a new one); both give the same bytes and the same rejections. "
             "*msgpack* is a plain `unpackb` / `packb` of the same message, no validation, for "
             "scale. Decoding takes msgspec's path when the payload is exactly what `encode()` "
             "writes (every pac sender, and any client that writes the documented key order "
             "with float64 floats); any other payload "
             "(another field order, float32, extra fields) and every rejection takes the "
             "general path, which costs about what the previous codec did. Best of 5 × "
             f"{n} calls in CPU time of the process, on a shared 2-core machine under other "
             "load: the numbers move by ±20 % between runs, the ratios less.", "",
             f"Machine: {platform.machine()}, Python {platform.python_version()}, msgspec "
             f"{msgspec.__version__}, msgpack {'.'.join(map(str, msgpack.version))}, numpy "
             f"{np.__version__}.", "",
             "| message | step | before µs | now µs | × faster | msgpack µs |",
             "|---|---|---:|---:|---:|---:|"]
    for name, step, before, now, plain in rows:
        p = "" if math.isnan(plain) else f"{plain:.2f}"
        lines.append(f"| {name} | {step} | {before:.2f} | {now:.2f} | {before / now:.1f} | {p} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls; print only")
    args = ap.parse_args(argv)
    n = 300 if args.quick else 3000
    text = render(measure(n), n)
    print(text)
    if not args.quick:
        replace_section(Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md",
                        HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
