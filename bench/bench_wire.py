"""Cost of the wire codec per message: pac.wire (msgspec) against the Python codec it replaced.

    .venv/bin/python bench/bench_wire.py                 # writes "## Wire codec" of
                                                         #   docs/benchmarks.md
    .venv/bin/python bench/bench_wire.py --quick         # fewer calls, prints only
    .venv/bin/python bench/bench_wire.py --out-dir DIR   # writes DIR/benchmarks.md instead

For each message type: decode + validate (``decode_<message>(payload, run=...)``, and with the
scenario's ``wire.Bounds`` for the messages the services check), and build + encode (the
constructor, which validates, then ``encode()``). The baseline is ``bench/wire_baseline.py``,
a copy of the previous codec, timed in the same process on the same messages; plain
``msgpack.unpackb`` / ``packb`` (no validation at all) is shown for scale. Best of 5 repeats
of N calls, in CPU time of this process. The section's text is ``bench/templates/wire.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import report  # bench/ is on sys.path when run as a script
import wire_baseline as old

from pac import wire
from pac.core import scenario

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


@dataclass(frozen=True)
class Row:
    message: str
    step: str
    before: float  # CPU seconds per call, bench/wire_baseline.py
    now: float  # CPU seconds per call, pac.wire
    msgpack: float  # CPU seconds per call of plain msgpack, nan where not measured


def message_rows(name: str, kw: dict[str, Any], n: int, b: wire.Bounds, ob: old.Bounds
                 ) -> list[Row]:
    """The rows of one message type."""
    def cpu(fn: Callable[[], Any]) -> float:
        return report.per_call(fn, n, clock=time.process_time)

    new_cls, old_cls = getattr(wire, name), getattr(old, name)
    payload = new_cls(**kw).encode()
    assert payload == old_cls(**kw).encode(), name  # same bytes
    new_dec, old_dec = getattr(wire, DECODER[name]), getattr(old, DECODER[name])
    assert new_dec(payload) == new_cls(**kw)
    plain = msgpack.unpackb(payload)
    rows = [Row(name, "decode + validate", cpu(lambda: old_dec(payload, run=RUN)),
                cpu(lambda: new_dec(payload, run=RUN)), cpu(lambda: msgpack.unpackb(payload)))]
    if name in BOUNDED:
        rows.append(Row(name, "… with the scenario's bounds",
                        cpu(lambda: old_dec(payload, run=RUN, bounds=ob)),
                        cpu(lambda: new_dec(payload, run=RUN, bounds=b)), math.nan))
    if name == "WorkerReport":  # the general path: a foreign key order, a rejection
        other = msgpack.packb(dict(reversed(plain.items())))
        bad = msgpack.packb(plain | {"x": [0.0, math.nan, 0.0]})
        rows.append(Row(name, "decode, keys in another order", cpu(lambda: old_dec(other)),
                        cpu(lambda: new_dec(other)), cpu(lambda: msgpack.unpackb(other))))
        rows.append(Row(name, "reject (NaN in x)", cpu(lambda: old.try_decode(old_dec, bad)),
                        cpu(lambda: wire.try_decode(new_dec, bad)), math.nan))
    rows.append(Row(name, "build + encode", cpu(lambda: old_cls(**kw).encode()),
                    cpu(lambda: new_cls(**kw).encode()), cpu(lambda: msgpack.packb(plain))))
    return rows


def measure(n: int) -> list[Row]:
    sc = scenario.load("sim1")
    b, ob = wire.Bounds.for_scenario(sc), old.Bounds.for_scenario(sc)
    return [row for name, kw in MESSAGES.items() for row in message_rows(name, kw, n, b, ob)]


def render(rows: list[Row], n: int, info: dict[str, str]) -> str:
    """The section "## Wire codec"."""
    def us(s: float) -> str:
        return "" if math.isnan(s) else f"{s * 1e6:.2f}"

    cells = [[r.message, r.step, us(r.before), us(r.now), f"{report.ratio(r.before, r.now):.1f}",
              us(r.msgpack)] for r in rows]
    return report.render_template(
        "wire.md", calls=n, machine=report.machine_line(info, ["msgspec", "msgpack", "numpy"]),
        table=report.table(["message", "step", "before µs", "now µs", "× faster", "msgpack µs"],
                           cells, align="llrrrr"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls; print only")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="write the section into DIR/benchmarks.md (default: docs/ for a full "
                         "run; nothing with --quick)")
    args = ap.parse_args(argv)
    n = 300 if args.quick else 3000
    text = render(measure(n), n, report.machine_info())
    report.publish(text, args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
