"""Cost of the wire codec per message: pac.wire (msgspec) against the codec of an earlier commit.

    .venv/bin/python bench/bench_wire.py                 # writes "## Wire codec" of
                                                         #   docs/benchmarks.md
    .venv/bin/python bench/bench_wire.py --quick         # fewer calls, prints only
    .venv/bin/python bench/bench_wire.py --out-dir DIR   # writes DIR/benchmarks.md instead
    .venv/bin/python bench/bench_wire.py --baseline REV  # against pac.wire at REV
    .venv/bin/python bench/bench_wire.py --since REV     # writes "## Message structs":
                                                         #   against REV, the dataclass twins

For each message type: decode + validate (``decode_<message>(payload, run=...)``, and with the
scenario's ``wire.Bounds`` for the messages the services check), and build + encode (the
constructor, which validates, then ``encode()``). The baseline is ``pac.wire`` at ``--baseline``
(default ``baseline.DEFAULT_REV``, the Python codec before msgspec), checked out in a temporary
worktree; ``bench/side.py wire N`` measures each tree in a fresh interpreter, the two
alternating, best of 5 passes of N calls each, in CPU time of that process. Both must give the
same message (the same bytes but for the version's fields ``v`` and ``epoch``). Plain
``msgpack.unpackb`` / ``packb`` (no validation at all) is shown for scale.
The section's text is ``bench/templates/wire.md`` (with ``--since``, ``wire_structs.md``).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import baseline  # bench/ is on sys.path when run as a script
import msgpack
import report

PASSES = 5
VERSION_FIELDS = ("v", "epoch")


@dataclass(frozen=True)
class Row:
    message: str
    step: str
    before: float  # CPU seconds per call, pac.wire at the baseline commit
    now: float  # CPU seconds per call, pac.wire of this tree
    msgpack: float  # CPU seconds per call of plain msgpack, nan where not measured


def best(passes: list[list[dict[str, Any]]], field: str) -> list[float]:
    """Per row, the least of the passes' ``field`` (nan where a row has none)."""
    return [min((math.nan if p[i][field] is None else p[i][field]) for p in passes)
            for i in range(len(passes[0]))]


def same_message(old_hex: str, new_hex: str) -> bool:
    """Whether two payloads (hex) carry the same fields and values, leaving out those that
    name the protocol's version (``v``, and ``epoch`` since v2): the same bytes where both
    trees speak one version. Truth's J of v2 is its ``theta["J"]`` of v3."""
    def fields(payload: str) -> dict[str, Any]:
        d = msgpack.unpackb(bytes.fromhex(payload)) if payload else {}
        if isinstance(d.get("theta"), dict) and "J" in d["theta"] and "wid" not in d:
            d = {k: v for k, v in d.items() if k != "theta"} | {"J": d["theta"]["J"]}
        return {k: v for k, v in d.items() if k not in VERSION_FIELDS}

    return fields(old_hex) == fields(new_hex)


def measure(n: int, rev: str) -> list[Row]:
    """The rows, each side measured in PASSES fresh interpreters, baseline and now alternating."""
    old: list[list[dict[str, Any]]] = []
    new: list[list[dict[str, Any]]] = []
    with baseline.checkout(rev) as tree:
        for _ in range(PASSES):
            old.append(baseline.side(tree, "wire", str(n)))
            new.append(baseline.side(report.ROOT, "wire", str(n)))
    for o, w in zip(old[0], new[0], strict=True):
        assert (o["message"], o["step"]) == (w["message"], w["step"]), (o, w)
        assert same_message(o["payload"], w["payload"]), f"{w['message']}: not the same at {rev}"
    return [Row(w["message"], w["step"], before, now, plain) for w, before, now, plain in zip(
        new[0], best(old, "seconds"), best(new, "seconds"), best(new, "msgpack"), strict=True)]


def render(rows: list[Row], n: int, rev: str, info: dict[str, str],
           template: str = "wire.md") -> str:
    """The section of ``template``: "## Wire codec", or "## Message structs"."""
    def us(s: float) -> str:
        return "" if math.isnan(s) else f"{s * 1e6:.2f}"

    cells = [[r.message, r.step, us(r.before), us(r.now), f"{report.ratio(r.before, r.now):.1f}",
              us(r.msgpack)] for r in rows]
    return report.render_template(
        template, calls=n, passes=PASSES, baseline=baseline.describe(rev),
        machine=report.machine_line(info, ["msgspec", "msgpack", "numpy"]),
        table=report.table(["message", "step", "before µs", "now µs", "× faster", "msgpack µs"],
                           cells, align="llrrrr"))


def main(argv: list[str] | None = None) -> int:
    ap = report.parser(__doc__)
    ap.add_argument("--baseline", default=baseline.DEFAULT_REV, metavar="REV",
                    help="the commit whose pac.wire is the baseline (default: %(default)s, "
                         "the codec before msgspec)")
    ap.add_argument("--since", default=None, metavar="REV",
                    help="measure against REV, the messages as dataclasses beside their wire "
                         "structs, into the section \"## Message structs\"")
    args = ap.parse_args(argv)
    n = 300 if args.quick else 3000
    rev = args.since or args.baseline
    rows = measure(n, rev)
    text = render(rows, n, rev, report.machine_info(),
                  "wire_structs.md" if args.since else "wire.md")
    report.publish(text, args.out_dir or (None if args.quick else report.DOCS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
