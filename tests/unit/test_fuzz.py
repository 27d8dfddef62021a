"""Property-based fuzzing of every decoder and key parser of ``pac.wire``.

The property (docs/protocol.md §8: "a receiver validates every payload completely and drops it
on the first violation ... it never crashes on input"; docs/architecture.md §7 "worker reports
garbage"):
for any input a decoder either

* returns a message of its type that meets the caller's expectations (``run``, ``k``, ``wid``,
  ``fid``) and whose ``encode()`` decodes to an equal message with the same bytes, or
* raises :class:`~pac.wire.WireError` with a :class:`~pac.wire.RejectReason`,

never anything else, within :data:`TIME_BOUND_S`, and — measured with ``tracemalloc`` on the
large payloads — within :data:`ALLOC_BOUND_BYTES` whatever sizes the payload's headers claim.
The key parsers either return the parts that rebuild the very same key or raise WireError.

Inputs: random bytes; msgpack of arbitrary nested values (maps, arrays, str, bin, ext, ints
from -2⁶³ to 2⁶⁴-1, floats with NaN/±inf, bools, nil); structure-aware mutations of valid
messages (a field dropped, retyped, made non-finite or huge, another run or version, extra
fields, deep nesting, oversize strings, arrays and maps); payloads near and over
``MAX_PAYLOAD_BYTES`` and headers claiming 2³²-1 elements; random and mutated keys.

Budget: the ``max_examples`` of the tests below add up to :data:`EXAMPLES_PLANNED` (≥ 10 000)
generated cases per run; each test counts the examples it really ran and the last test of
the module prints the counts and asserts their sum, and that every rejection reason and some
acceptances were seen (a fuzzer that only ever takes one branch tests nothing).
"""

from __future__ import annotations

import collections
import math
import string
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import msgpack
import msgspec
import pytest
import wire_strategies
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pac import wire
from pac.wire import MAX_PAYLOAD_BYTES, RejectReason, WireError

#: 10 000 generated cases (~2 min): in `make test`, not in `make test-fast`.
pytestmark = pytest.mark.slow

#: Bound on one decode [s of this thread's CPU time: a loaded machine's scheduling does not
#: count, which can take 2.4 s of wall time for 3 bytes]. The worst case measured on the 2-core
#: CI machine is ≈ 25 ms (a 64 KiB payload of 60 000 empty arrays: unpacked, then refused after
#: MAX_VALUES of them; 150 ms if every one were visited); a spinning or super-linear path
#: would blow it by orders of magnitude.
TIME_BOUND_S = 2.0
#: Bound on the peak memory one decode allocates. Measured worst ≈ 4.3 MB (64 KiB of tiny
#: maps: a Python dict per 3 payload bytes); the bound is what matters: it does not depend
#: on the 2³²-1 elements a header may claim.
ALLOC_BOUND_BYTES = 32 * 2**20

DECODERS: dict[str, Callable[..., wire.Message]] = {
    "Measurement": wire.decode_measurement,
    "Truth": wire.decode_truth,
    "WorkerReport": wire.decode_worker_report,
    "WorkerReports": wire.decode_worker_reports,
    "FusionControl": wire.decode_fusion_control,
    "FusionState": wire.decode_fusion_state,
    "HeadingCommand": wire.decode_heading_command,
    "Bank": wire.decode_bank,
}
CLASSES: dict[str, Any] = {
    "Measurement": wire.Measurement, "Truth": wire.Truth, "WorkerReport": wire.WorkerReport,
    "WorkerReports": wire.WorkerReports,
    "FusionControl": wire.FusionControl, "FusionState": wire.FusionState,
    "HeadingCommand": wire.HeadingCommand, "Bank": wire.Bank,
}
KIND_NAME = {wire.KeyKind.MEASUREMENT: "Measurement", wire.KeyKind.TRUTH: "Truth",
             wire.KeyKind.WORKER_REPORT: "WorkerReport",
             wire.KeyKind.WORKER_REPORTS: "WorkerReports",
             wire.KeyKind.FUSION_CONTROL: "FusionControl",
             wire.KeyKind.FUSION_STATE: "FusionState",
             wire.KeyKind.HEADING_CMD: "HeadingCommand", wire.KeyKind.FUSION_BANK: "Bank"}
FIELDS = sorted({"v", "run", "epoch", "k", "t", "z", "u_applied", "psi_cmd", "x", "J", "wid",
                 "theta",
                 "loglik", "u", "P", "fid", "posterior", "alive", "missing", "fallback",
                 "rejected", "slots", "leader", "streak", "added", "move", "bank", "id",
                 "reports"})

# examples per test: the sum is the per-run budget asserted at the end
N_BYTES = 4200
N_MSGPACK = 1000
N_ROUND_TRIP = 800
N_MUTATION = 1800
N_CONSTRUCT = 500
N_HUGE = 40
N_CLAIMS = 200
N_DEEP = 150
N_KEYS = 1500
N_DECODE_ANY = 800
N_SERVICES = 400
EXAMPLES_PLANNED = (N_BYTES + N_MSGPACK + N_ROUND_TRIP + N_MUTATION + N_CONSTRUCT + N_HUGE
                    + N_CLAIMS + N_DEEP + N_KEYS + N_DECODE_ANY + N_SERVICES)
assert EXAMPLES_PLANNED >= 10_000

#: Local settings, not a global profile (that would change other modules' hypothesis tests).
_HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]


def fuzz(n: int) -> settings:
    return settings(max_examples=n, deadline=None, suppress_health_check=_HEALTH,
                    print_blob=True)


#: test name -> examples run; reason -> rejections seen; "accepted" -> decodes that returned
EXAMPLES: collections.Counter[str] = collections.Counter()
OUTCOMES: collections.Counter[str] = collections.Counter()
PEAK = {"bytes": 0, "seconds": 0.0}


# ------------------------------------------------------------------------------ the property


def check(name: str, payload: Any, *, timed: bool = True, **kw: Any) -> wire.Message | None:
    """Decode with ``DECODERS[name]``: a valid message (checked) or WireError, in bounded time
    (not ``timed`` under tracemalloc, which slows a decode down several times)."""
    decoder = DECODERS[name]
    t0 = time.thread_time()
    try:
        msg = decoder(payload, **kw)
    except WireError as exc:
        elapsed = time.thread_time() - t0
        assert isinstance(exc.reason, RejectReason)
        assert str(exc)
        OUTCOMES[exc.reason.value] += 1
        msg = None
    else:
        elapsed = time.thread_time() - t0
        OUTCOMES["accepted"] += 1
        check_valid(name, msg, **kw)
    if timed:
        PEAK["seconds"] = max(PEAK["seconds"], elapsed)
        assert elapsed < TIME_BOUND_S, f"{name} took {elapsed:.3f} s on {len(payload)} bytes"
    return msg


def check_valid(name: str, msg: Any, **kw: Any) -> None:
    """An accepted message: right type, the caller's expectations, a faithful re-encode."""
    assert type(msg) is CLASSES[name]
    for one in getattr(msg, "reports", (msg,)):  # a batch: the expectations of each entry
        if kw.get("run") is not None and one.run is not None:
            assert one.run == kw["run"]
    for attr in ("k", "wid", "fid", "id"):
        if kw.get(attr) is not None:
            assert getattr(msg, attr) == kw[attr]
    again = msg.encode()
    assert len(again) <= MAX_PAYLOAD_BYTES
    back = DECODERS[name](again, **kw)
    assert back == msg
    assert back.encode() == again


def check_all(payload: Any, run: str | None = None) -> None:
    for name in DECODERS:
        check(name, payload, run=run)


def traced(fn: Callable[[], Any]) -> int:
    """Peak bytes ``fn()`` allocates (tracemalloc)."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base, _ = tracemalloc.get_traced_memory()
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    PEAK["bytes"] = max(PEAK["bytes"], peak - base)
    return peak - base


# ------------------------------------------------------------------------------ strategies

ID_FIRST = string.ascii_letters + string.digits  # the one id rule: pac.core.checks.ID_PATTERN
ID_CHARS = ID_FIRST + "_-"
ids = st.builds(lambda a, b: a + b, st.sampled_from(ID_FIRST),
                st.text(ID_CHARS, max_size=12)) | st.sampled_from(["j1", "j2", "a", "b"])
runs = st.text(string.ascii_letters + string.digits + "-_.!~", min_size=1, max_size=16)
param_names = st.sampled_from(["J", "C", "T", "gain", "_x"]) | st.from_regex(
    r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True)
ticks = st.integers(0, wire.MAX_TICK)
reals = st.floats(-1e6, 1e6, allow_nan=False) | st.integers(-10**6, 10**6)
anyfinite = st.floats(allow_nan=False, allow_infinity=False)
vec3 = st.tuples(reals, reals, reals)


@st.composite
def covariances(draw: st.DrawFn) -> list[list[float]]:
    d = [draw(st.floats(0.0, 1e6)) for _ in range(3)]
    o = [draw(st.floats(-1e3, 1e3)) for _ in range(3)]
    return [[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]]


@st.composite
def posteriors(draw: st.DrawFn, wids: list[str] | None = None) -> dict[str, float]:
    keys = wids if wids is not None else draw(st.lists(ids, unique=True, max_size=6))
    if not keys:
        return {}
    w = [draw(st.floats(0.0, 1.0)) for _ in keys]
    total = math.fsum(w)
    if total <= 0.0:
        return {keys[0]: 1.0, **{k: 0.0 for k in keys[1:]}}
    return {k: min(1.0, x / total) for k, x in zip(keys, w, strict=True)}


@st.composite
def fusion_controls(draw: st.DrawFn) -> wire.FusionControl:
    wids = draw(st.lists(ids, unique=True, max_size=8))
    cut = draw(st.integers(0, len(wids)))
    post = draw(posteriors(wids[:cut]))
    return wire.FusionControl(run=draw(runs), epoch=draw(wire_strategies.epochs),
        k=draw(ticks), fid=draw(ids), u=draw(reals),
                              posterior=post, x=draw(vec3), alive=tuple(wids[:cut]),
                              missing=tuple(wids[cut:]), fallback=not post,
                              rejected=draw(st.integers(0, 2**63 - 1)))


def _opt(s: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.none() | s


VALID: dict[str, st.SearchStrategy[Any]] = {
    "Measurement": st.builds(wire.Measurement, run=runs, epoch=wire_strategies.epochs,
        k=ticks, t=reals, z=reals,
                             u_applied=reals, psi_cmd=reals),
    "Truth": st.builds(wire.Truth, run=runs, epoch=wire_strategies.epochs, k=ticks, t=reals,
                       x=st.lists(reals, min_size=1, max_size=6).map(tuple),
                       theta=st.dictionaries(param_names, reals, min_size=1, max_size=4)),
    "WorkerReport": st.builds(wire.WorkerReport, run=runs, epoch=wire_strategies.epochs,
        k=ticks, wid=ids,
                              theta=st.dictionaries(param_names, reals, min_size=1,
                                                    max_size=4),
                              loglik=reals, u=reals, x=vec3, P=covariances()),
    "WorkerReports": wire_strategies.report_batches(reals),
    "FusionControl": fusion_controls(),
    "FusionState": st.builds(wire.FusionState, run=runs, epoch=wire_strategies.epochs,
        k=ticks, fid=ids, x=vec3,
                             P=covariances(), posterior=posteriors(),
                             bank=_opt(wire_strategies.bank_snapshots())),
    "Bank": wire_strategies.banks(),
    "HeadingCommand": st.builds(wire.HeadingCommand, psi_cmd=reals, run=_opt(runs),
                                t=_opt(reals), k=_opt(ticks)),
}
valid_messages = st.one_of(*VALID.values())

#: msgpack scalars: every type it can carry, the edge values of ints, non-finite floats
ints64 = st.integers(-(2**63), 2**64 - 1) | st.sampled_from(
    [0, 1, -1, 2**31, 2**32, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), wire.MAX_TICK,
     wire.MAX_TICK + 1, 1_000_000])
scalars = (st.none() | st.booleans() | ints64 | st.floats() | st.text(max_size=16)
           | st.binary(max_size=16)
           | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)))
field_names = st.sampled_from(FIELDS) | st.text(max_size=8)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(field_names, inner, max_size=5),
    max_leaves=12)


def pack(obj: Any, single: bool = False) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True, use_single_float=single)
    return out


def as_map(msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = msgpack.unpackb(msg.encode())
    return out


def nest(value: Any, depth: int, as_dict: bool) -> Any:
    for _ in range(depth):
        value = {"n": value} if as_dict else [value]
    return value


# -------------------------------------------------------------------------- mutations

HUGE = [2**63 - 1, 2**63, 2**64 - 1, -(2**63), 10**18, wire.MAX_TICK + 1, 1e308, -1e308,
        5e-324, 1.7976931348623157e308]
NONFINITE = [math.nan, math.inf, -math.inf]
BAD_VERSIONS = [0, 2, -1, 99, 2**64 - 1, "1", 1.0, True, None, [1]]
BAD_RUNS = ["", "a b", "x" * 129, "é", "\x00", 7, None, b"run"]
CONTAINERS = ("x", "P", "theta", "posterior", "alive", "missing", "slots", "move", "bank")


@st.composite
def mutation(draw: st.DrawFn, m: dict[str, Any]) -> str:
    """Apply one structure-aware mutation to ``m`` in place; returns its name."""
    keys = sorted(m)
    op = draw(st.sampled_from(["drop", "retype", "nonfinite", "huge", "run", "version",
                               "extra", "nest", "oversize", "inner", "bool", "id"]))
    key = draw(st.sampled_from(keys)) if keys else "v"
    if op == "drop" and keys:
        del m[key]
    elif op == "retype":
        m[key] = draw(values)
    elif op == "nonfinite":
        m[key] = draw(st.sampled_from(NONFINITE))
    elif op == "huge":
        m[key] = draw(st.sampled_from(HUGE))
    elif op == "run":
        m["run"] = draw(st.sampled_from(BAD_RUNS) | runs)
    elif op == "version":
        m["v"] = draw(st.sampled_from(BAD_VERSIONS))
    elif op == "extra":  # fields of other messages, or unknown ones: ignored by the decoder
        others = [f for f in FIELDS if f not in m]
        names = st.text(max_size=8).map(lambda s: "x_" + s)
        if others:
            names = names | st.sampled_from(others)
        m.update(draw(st.dictionaries(names, values, min_size=1, max_size=4)))
    elif op == "nest":
        m[key] = nest(m.get(key), draw(st.integers(1, 12)), draw(st.booleans()))
    elif op == "oversize":
        what = draw(st.sampled_from(["str", "list", "map", "ids"]))
        n = draw(st.sampled_from([65, 129, 257, 1025, 5000, 70_000]))
        if what == "str":
            m[draw(st.sampled_from(["run", "wid", "fid", key]))] = "x" * n
        elif what == "list":
            m[draw(st.sampled_from(["x", "alive", "missing", key]))] = [0.0] * min(n, 1100)
        elif what == "map":
            name = draw(st.sampled_from(["posterior", "theta", key]))
            m[name] = {f"w{i}": 0.0 for i in range(min(n, 1100))}
        else:
            m["alive"] = [f"w{i}" for i in range(min(n, 1100))]
    elif op == "inner":
        name = draw(st.sampled_from([c for c in CONTAINERS if c in m] or ["x"]))
        box = m.get(name)
        repl = draw(values | st.sampled_from(NONFINITE + HUGE))
        if isinstance(box, list) and box:
            i = draw(st.integers(0, len(box) - 1))
            row = box[i]
            if isinstance(row, list) and row and draw(st.booleans()):
                row[draw(st.integers(0, len(row) - 1))] = repl
            elif draw(st.booleans()):
                box[i] = repl
            else:
                box.append(repl) if draw(st.booleans()) else box.pop(i)
        elif isinstance(box, dict) and box:
            k = draw(st.sampled_from(sorted(box)))
            if draw(st.booleans()):
                box[k] = repl
            else:
                box[draw(st.text(max_size=70))] = box.pop(k)
        else:
            m[name] = repl
    elif op == "bool":
        m[key] = draw(st.sampled_from([True, False, 1, 0, 1.0, "true", None]))
    else:  # ids: bad syntax for wid/fid/run
        bad = st.sampled_from(["", "*", "**", "a/b", "$x", "-x", ".x", "x" * 65, "a b", "é"])
        m[draw(st.sampled_from(["wid", "fid", key]))] = draw(bad)
    return str(op)


# ---------------------------------------------------------------------------------- tests


@fuzz(N_BYTES)
@given(st.binary(max_size=600), st.none() | runs)
def test_random_bytes(payload: bytes, run: str | None) -> None:
    EXAMPLES["random_bytes"] += 1
    check_all(payload, run)
    check_all(bytearray(payload), run)


@fuzz(N_MSGPACK)
@given(values | st.dictionaries(field_names, values, max_size=10), st.booleans(),
       st.booleans(), st.none() | runs)
def test_arbitrary_msgpack(obj: Any, with_v: bool, single: bool, run: str | None) -> None:
    """Nested maps/arrays of every msgpack type; usually a map with a valid ``v`` so the
    decoders get past the version check to the field validators."""
    EXAMPLES["arbitrary_msgpack"] += 1
    if with_v and isinstance(obj, dict):
        obj = {**obj, "v": wire.PROTOCOL_VERSION}
    try:
        payload = pack(obj, single)
    except OverflowError:  # a double beyond float32's range: pack it as a double
        payload = pack(obj)
    check_all(payload, run)


@fuzz(N_ROUND_TRIP)
@given(valid_messages, st.booleans())
def test_valid_messages_round_trip(msg: Any, single: bool) -> None:
    """Senders validate too (docs/protocol.md §8): whatever a constructor accepts decodes to an
    equal message, with the receiver's own expectations set to the message's."""
    EXAMPLES["round_trip"] += 1
    name = type(msg).__name__
    kw: dict[str, Any] = {"run": msg.reports[0].run if name == "WorkerReports" else msg.run}
    if name not in ("HeadingCommand", "WorkerReports"):
        kw["k"] = msg.k
    if name == "WorkerReport":
        kw["wid"] = msg.wid
    if name == "WorkerReports":
        kw["id"] = msg.id
    if name in ("FusionControl", "FusionState", "Bank"):
        kw["fid"] = msg.fid
    assert check(name, msg.encode(), **kw) == msg
    assert check(name, pack(as_map(msg) | {"extra": [1, {"x": None}]}), **kw) == msg  # ignored


@fuzz(N_MUTATION)
@given(valid_messages, st.data())
def test_mutated_valid_messages(msg: Any, data: st.DataObject) -> None:
    """1-3 structure-aware mutations of a valid message, decoded by its own decoder (with or
    without the receiver's expectations) and by one other."""
    name = type(msg).__name__
    m = as_map(msg)
    ops = [data.draw(mutation(m)) for _ in range(data.draw(st.integers(1, 3)))]
    single = data.draw(st.booleans())  # floats as float32
    try:
        payload = pack(m, single)
    except (OverflowError, ValueError):  # msgpack cannot carry it: no payload to test
        assume(False)
        raise
    EXAMPLES["mutation"] += 1
    run = msg.reports[0].run if name == "WorkerReports" else msg.run
    kw: dict[str, Any] = {"run": data.draw(st.sampled_from([None, run, "other-run"]))}
    if name not in ("HeadingCommand", "WorkerReports") and data.draw(st.booleans()):
        kw["k"] = data.draw(st.sampled_from([msg.k, msg.k + 1]))
    if name == "WorkerReport" and data.draw(st.booleans()):
        kw["wid"] = data.draw(st.sampled_from([msg.wid, "j9"]))
    if name == "WorkerReports" and data.draw(st.booleans()):
        kw["id"] = data.draw(st.sampled_from([msg.id, "j9"]))
    if name in ("FusionControl", "FusionState", "Bank") and data.draw(st.booleans()):
        kw["fid"] = data.draw(st.sampled_from([msg.fid, "zz"]))
    out = check(name, payload, **kw)
    if out is not None and set(ops) <= {"extra"} and kw["run"] in (None, run) \
            and not single and not {"k", "wid", "fid", "id"} & set(kw):
        assert out == msg  # only ignored fields were added
    other = data.draw(st.sampled_from([n for n in DECODERS if n != name]))
    check(other, payload, run=kw["run"])


@fuzz(N_CONSTRUCT)
@given(st.sampled_from(sorted(CLASSES)), st.data())
def test_constructors_raise_only_wire_error(name: str, data: st.DataObject) -> None:
    """The message constructors (what every decoder ends in) on Python values msgpack cannot
    carry: ints beyond 64 bits, tuples, sets, numpy-free objects; valid or WireError."""
    EXAMPLES["construct"] += 1
    valid = as_map(data.draw(VALID[name]))
    del valid["v"]  # the version is the encoding's, not an argument
    weird = st.one_of(values, st.integers(), st.sampled_from(
        [10**400, -(10**400), (1.0, 2.0, 3.0), {1, 2}, frozenset(), object(), math.nan]))
    for _ in range(data.draw(st.integers(1, 3))):
        valid[data.draw(st.sampled_from(sorted(valid)))] = data.draw(weird)
    try:
        msg = CLASSES[name](**valid)
    except WireError as exc:
        OUTCOMES[exc.reason.value] += 1
        return
    OUTCOMES["accepted"] += 1
    assert check(name, msg.encode()) == msg


HUGE_KINDS = ["str", "bin", "ext", "nils", "empty_arrays", "tiny_maps", "floats", "random",
              "valid_padded", "valid_truncated", "deep_arrays"]


def huge_payload(kind: str, size: int, seed: int) -> bytes:
    """A payload of exactly ``size`` bytes (a few bytes more for the structured kinds)."""
    head = b"\x82\xa1v\x01\xa1x"  # {"v": 1, "x": ...}
    if kind in ("str", "bin", "ext"):
        tag = {"str": b"\xdb", "bin": b"\xc6", "ext": b"\xc9"}[kind]
        n = max(0, size - len(head) - 5 - (kind == "ext"))
        return head + tag + n.to_bytes(4, "big") + (b"\x05" if kind == "ext" else b"") + \
            b"x" * n
    if kind in ("nils", "empty_arrays", "tiny_maps", "floats"):
        unit = {"nils": b"\xc0", "empty_arrays": b"\x90", "tiny_maps": b"\x81\xa0\xc0",
                "floats": b"\xcb" + b"\x3f\xf0" + b"\x00" * 6}[kind]
        per_row = min(1024, 60_000 // len(unit))
        row = b"\xdc" + per_row.to_bytes(2, "big") + unit * per_row
        rows = max(1, (size - len(head) - 3) // len(row))
        return head + b"\xdc" + rows.to_bytes(2, "big") + row * rows
    if kind == "random":
        import random

        return random.Random(seed).randbytes(size)
    if kind == "deep_arrays":  # nested up to msgpack's own stack limit and beyond
        depth = 960 + seed % 160
        return b"\x91" * depth + b"\xc0"
    m = as_map(wire.Measurement(run="r", epoch=1, k=1, t=0.1, z=0.5, u_applied=0.0, psi_cmd=10.0))
    base = len(pack(m | {"pad": ""}))
    pad = max(0, size - base - 4)  # str16/str32 header
    payload = pack(m | {"pad": "p" * pad})
    return payload if kind == "valid_padded" else payload[: -1 - seed % 64]


@fuzz(N_HUGE)
@given(st.sampled_from(HUGE_KINDS),
       st.integers(MAX_PAYLOAD_BYTES - 2048, MAX_PAYLOAD_BYTES + 2048)
       | st.sampled_from([MAX_PAYLOAD_BYTES - 1, MAX_PAYLOAD_BYTES, MAX_PAYLOAD_BYTES + 1]),
       st.integers(0, 2**16))
def test_payloads_near_and_over_the_size_cap(kind: str, size: int, seed: int) -> None:
    """Over the cap: rejected for size whatever it holds. At or under: a valid padded
    message is accepted, anything else rejected; time and allocation bounded."""
    EXAMPLES["huge"] += 1
    payload = huge_payload(kind, size, seed)
    name = ["Measurement", "WorkerReport", "FusionControl"][seed % 3]
    if kind.startswith("valid"):
        name = "Measurement"
    peak = traced(lambda: check(name, payload, timed=False))
    assert peak < ALLOC_BOUND_BYTES, f"{kind}: {peak} bytes allocated for {len(payload)}"
    msg = check(name, payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        with pytest.raises(WireError) as info:
            DECODERS[name](payload)
        assert info.value.reason is RejectReason.SIZE
    elif kind == "valid_padded":
        assert msg is not None
    elif kind != "random":
        assert msg is None


@fuzz(N_CLAIMS)
@given(st.sampled_from([b"\xdc", b"\xdd", b"\xde", b"\xdf", b"\xda", b"\xdb", b"\xc5",
                        b"\xc6", b"\xc8", b"\xc9", b"\xd9", b"\xc4", b"\xc7"]),
       st.sampled_from([2**32 - 1, 2**31, 2**16 - 1, 1025, 257, 65_537]),
       st.binary(max_size=64), st.booleans())
def test_length_headers_claiming_more_than_is_there(tag: bytes, claim: int, rest: bytes,
                                                    in_map: bool) -> None:
    """Array/map/str/bin/ext headers claiming up to 2³²-1 elements: rejected without
    allocating for the claim."""
    EXAMPLES["claims"] += 1
    width = {b"\xdc": 2, b"\xde": 2, b"\xda": 2, b"\xc5": 2, b"\xc8": 2, b"\xd9": 1,
             b"\xc4": 1, b"\xc7": 1}.get(tag, 4)
    header = tag + (claim % (1 << (8 * width))).to_bytes(width, "big")
    if tag in (b"\xc8", b"\xc9", b"\xc7"):
        header += b"\x01"  # ext type
    payload = (b"\x82\xa1v\x01\xa1x" if in_map else b"") + header + rest
    peak = traced(lambda: check("WorkerReport", payload, timed=False))
    assert peak < ALLOC_BOUND_BYTES
    assert check("FusionControl", payload) is None


@fuzz(N_DEEP)
@given(st.lists(st.sampled_from([b"\x91", b"\x81\xa0", b"\x81\xa1v", b"\xdc\x00\x01"]),
                min_size=1, max_size=4),
       st.integers(1, 1200) | st.integers(960, 1030),  # repr's limit is ~1000 levels
       st.sampled_from([b"\xc0", b"\x01", b""]))
def test_deep_nesting_at_the_top_level(units: list[bytes], depth: int, leaf: bytes) -> None:
    """Arrays and maps nested up to (and past) msgpack's own limit of 1024 levels: rejected
    (a map for depth, anything else as not a map), never anything else."""
    EXAMPLES["deep"] += 1
    payload = b"".join(units[i % len(units)] for i in range(depth)) + leaf
    for name in DECODERS:
        assert check(name, payload) is None


def test_deep_nesting_at_the_default_recursion_limit() -> None:
    """Top-level arrays 900 to 1040 deep at the interpreter's default recursion limit, on a
    fresh thread as a service's callback runs (hypothesis raises the limit while it runs a
    test, which would hide this from the test above). repr() of a ~1000-deep list raises
    RecursionError: a decoder that quotes the top level in its error message would let that
    RecursionError escape every decoder and try_decode, into the services."""
    assert sys.getrecursionlimit() <= 1000, "run outside hypothesis, at the default limit"
    escaped: list[str] = []

    def decode_all() -> None:
        for depth in range(900, 1040):
            for unit in (b"\x91", b"\xdc\x00\x01"):
                for name, decoder in DECODERS.items():
                    try:
                        decoder(unit * depth + b"\xc0")
                    except WireError:
                        pass
                    except Exception as exc:  # what must not happen
                        escaped.append(f"{name} at depth {depth}: {type(exc).__name__}")

    worker = threading.Thread(target=decode_all)
    worker.start()
    worker.join(60)
    assert not worker.is_alive()
    assert not escaped, escaped[:5]


# ------------------------------------------------------------------------------------ keys

KEY_CHUNKS = ["pac", "auv0", "plant", "measurement", "truth", "cmd", "heading", "worker",
              "fusion", "report", "reports", "control", "state", "bank", "alive", "j1", "a",
              "..", ".", "", "*", "**", "$*", "PAC", "auv0 ", "é", "\x00", "-j1", "x" * 65]


def valid_key(kind: str, vehicle: str, ident: str, role: str) -> str:
    return {"measurement": lambda: wire.measurement_key(vehicle),
            "truth": lambda: wire.truth_key(vehicle),
            "heading": lambda: wire.heading_cmd_key(vehicle),
            "report": lambda: wire.worker_report_key(vehicle, ident),
            "batch": lambda: wire.worker_batch_key(vehicle, ident),
            "control": lambda: wire.fusion_control_key(vehicle, ident),
            "state": lambda: wire.fusion_state_key(vehicle, ident),
            "bank": lambda: wire.fusion_bank_key(vehicle, ident),
            "alive": lambda: wire.alive_key(vehicle, role, ident)}[kind]()


valid_keys = st.builds(valid_key, st.sampled_from(["measurement", "truth", "heading", "report",
                                                   "batch", "control", "state", "bank",
                                                   "alive"]),
                       ids, ids, ids)


@st.composite
def mutated_keys(draw: st.DrawFn) -> str:
    chunks = draw(valid_keys).split("/")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(chunks)))
        op = draw(st.sampled_from(["replace", "insert", "delete", "case"]))
        new = draw(st.sampled_from(KEY_CHUNKS) | st.text(max_size=6))
        if op == "replace" and i < len(chunks):
            chunks[i] = new
        elif op == "insert":
            chunks.insert(i, new)
        elif op == "delete" and i < len(chunks) and len(chunks) > 1:
            del chunks[i]
        elif i < len(chunks):
            chunks[i] = chunks[i].upper()
    return "/".join(chunks)


keys = st.one_of(
    valid_keys, mutated_keys(),
    st.lists(st.sampled_from(KEY_CHUNKS) | ids, max_size=7).map("/".join),
    st.text(ID_CHARS + "/*$#? é\x00", max_size=80), st.text(max_size=40))


def rebuild(p: wire.ParsedKey) -> str:
    """The key a ParsedKey stands for, from the key builders."""
    v = p.vehicle
    if p.kind is wire.KeyKind.ALIVE:
        assert p.role is not None and p.id is not None
        return wire.alive_key(v, p.role, p.id)
    build = {wire.KeyKind.MEASUREMENT: lambda: wire.measurement_key(v),
             wire.KeyKind.TRUTH: lambda: wire.truth_key(v),
             wire.KeyKind.HEADING_CMD: lambda: wire.heading_cmd_key(v),
             wire.KeyKind.WORKER_REPORT: lambda: wire.worker_report_key(v, str(p.id)),
             wire.KeyKind.WORKER_REPORTS: lambda: wire.worker_batch_key(v, str(p.id)),
             wire.KeyKind.FUSION_CONTROL: lambda: wire.fusion_control_key(v, str(p.id)),
             wire.KeyKind.FUSION_STATE: lambda: wire.fusion_state_key(v, str(p.id)),
             wire.KeyKind.FUSION_BANK: lambda: wire.fusion_bank_key(v, str(p.id))}
    return build[p.kind]()


KEY_PARSERS: dict[wire.KeyKind, Callable[[str], Any]] = {
    wire.KeyKind.WORKER_REPORT: wire.wid_from_report_key,
    wire.KeyKind.WORKER_REPORTS: wire.id_from_batch_key,
    wire.KeyKind.FUSION_CONTROL: wire.fid_from_control_key,
    wire.KeyKind.FUSION_STATE: wire.fid_from_state_key,
    wire.KeyKind.ALIVE: wire.parse_alive_key,
}


def parse_or_none(fn: Callable[[Any], Any], key: Any) -> Any:
    t0 = time.thread_time()
    try:
        out = fn(key)
    except WireError as exc:
        assert exc.reason is RejectReason.KEY, (key, exc)
        OUTCOMES["key"] += 1
        out = None
    assert time.thread_time() - t0 < TIME_BOUND_S
    return out


@fuzz(N_KEYS)
@given(keys | st.sampled_from([None, b"pac/auv0/plant/truth", 7, ["pac"]]))
def test_key_parsers(key: Any) -> None:
    """parse_key and the five kind-specific parsers: the parts rebuild the same key, the
    kind-specific parsers agree with parse_key, or WireError (reason ``key``)."""
    EXAMPLES["keys"] += 1
    parsed = parse_or_none(wire.parse_key, key)
    if parsed is not None:
        OUTCOMES["key_ok"] += 1
        assert isinstance(key, str) and rebuild(parsed) == key
    for kind, parser in KEY_PARSERS.items():
        out = parse_or_none(parser, key)
        if parsed is not None and parsed.kind is kind:
            assert out == ((parsed.role, parsed.id) if kind is wire.KeyKind.ALIVE
                           else parsed.id)
        else:
            assert out is None


@fuzz(N_DECODE_ANY)
@given(keys, st.data())
def test_decode_any(key: str, data: st.DataObject) -> None:
    """A payload on any key: the decoder of that kind of key decides, the key's wid/fid is
    checked against the payload's, alive and non-protocol keys carry none."""
    EXAMPLES["decode_any"] += 1
    msg = data.draw(valid_messages)
    choice = data.draw(st.sampled_from(["valid", "mutated", "bytes"]))
    if choice == "valid":
        payload = msg.encode()
    elif choice == "mutated":
        m = as_map(msg)
        data.draw(mutation(m))
        try:
            payload = pack(m)
        except (OverflowError, ValueError):
            payload = b"\xc1"
    else:
        payload = data.draw(st.binary(max_size=200))
    run = data.draw(st.none() | st.just(getattr(msg, "run", None) if not isinstance(
        msg, wire.WorkerReports) else msg.reports[0].run))
    t0 = time.thread_time()
    try:
        out = wire.decode_any(key, payload, run=run)
    except WireError as exc:
        OUTCOMES[exc.reason.value] += 1
        out = None
    assert time.thread_time() - t0 < TIME_BOUND_S
    parsed = parse_or_none(wire.parse_key, key)
    if out is None:
        return
    OUTCOMES["accepted"] += 1
    assert parsed is not None and parsed.kind in KIND_NAME
    name = KIND_NAME[parsed.kind]
    ident = {"WorkerReport": "wid", "WorkerReports": "id", "FusionControl": "fid",
             "FusionState": "fid", "Bank": "fid"}.get(name)
    check_valid(name, out, run=run, **({ident: parsed.id} if ident else {}))


# ------------------------------------------------------------------- the services themselves

#: Finite values at and beyond every range of docs/protocol.md §4.5 (sim1: heading limit 180°,
#: state 18 000, control 1e6, loglik bound 0.2324), and the largest finite floats.
EXTREMES = st.sampled_from([1e308, -1e308, 1e300, 1.7976931348623157e308, 5e-324, 0.0, -0.0,
                            180.0, 180.0001, -180.0001, 18_000.0, 18_000.5, 1e6, 1e6 + 1,
                            -1e6 - 1, 0.2323, 0.2324, 50.0, -1e15, -1e16, 1.3e9, 1.3e9 * 1.01])


class Loop:
    """One plant, worker j1 and fusion replica a of a sim1 loop on the in-memory bus, driven
    directly (the services' own event handlers), shared by the examples."""

    def __init__(self) -> None:
        from pac.bus import MemoryNetwork
        from pac.core import scenario
        from pac.fusion.service import Fusion, FusionConfig
        from pac.plant.service import Plant, PlantConfig
        from pac.runtime import LoopRef
        from pac.workers.service import WorkerConfig, WorkerGroup

        self.sc = scenario.load("sim1", 5.0)
        net = MemoryNetwork()
        self.published: list[tuple[str, bytes]] = []
        net.bus().subscribe("pac/**", lambda k, p: self.published.append((k, p)))
        loop = LoopRef(self.sc, "r", fusion_ids=("a", "b"))
        self.fusion = Fusion(FusionConfig(loop, fid="a", deadline=0.1, speed=1.0), net.bus())
        self.plant = Plant(PlantConfig(loop), net.bus())
        self.plant.epoch = 1  # the epoch of the payloads built here
        self.worker = WorkerGroup(WorkerConfig(loop, "j1"), net.bus())
        self.bounds = wire.Bounds.for_scenario(self.sc)
        self.k = 0
        self.counted: collections.Counter[str] = collections.Counter()
        self.fusion.on_liveliness(wire.alive_key("auv0", "worker", "j1"), True)


LOOP: list[Loop] = []


@st.composite
def service_messages(draw: st.DrawFn, k: int) -> tuple[str, str, bytes]:
    """(kind, key, payload): a message of the loop's kinds near its tick k, with finite
    extremes in its physical fields."""
    num = EXTREMES | reals
    tick = draw(st.sampled_from([k, k + 1, k + 2, k + 9, k + 999_999, max(0, k - 60), 10**9]))
    kind = draw(st.sampled_from(["measurement", "report", "batch", "lie", "control",
                                 "command"]))
    if kind == "lie":  # in range, but not what hypothesis j1's filter can report (§8.1)
        from conftest import plausible_report

        real = plausible_report(LOOP[0].sc, "j1", tick, run="r")
        field, value = draw(st.sampled_from([
            ("u", real.u + 1.0), ("loglik", real.loglik + 0.5),
            ("P", tuple(tuple(1.01 * v for v in row) for row in real.P))]))
        return "report", wire.worker_report_key("auv0", "j1"), msgspec.structs.replace(
            real, **{field: value}).encode()
    P = draw(st.sampled_from([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], [[1e308, 0, 0],
                              [0, 1e308, 0], [0, 0, 1e308]]]))
    fields: dict[str, Any]
    if kind == "measurement":
        fields = {"run": "r", "k": tick, "t": 0.1 * tick, "z": draw(num),
                  "u_applied": draw(num), "psi_cmd": draw(num)}
        key = wire.measurement_key()
    elif kind in ("report", "batch"):
        fields = {"run": "r", "k": tick, "wid": "j1", "theta": {"J": 2560.0},
                  "loglik": draw(num), "u": draw(num), "x": [draw(num), 0.0, draw(num)],
                  "P": P}
        key = wire.worker_report_key("auv0", draw(st.sampled_from(["j1", "j2"])))
        if kind == "batch":  # that report, and one of j2 or of an id not in the bank
            epoch = draw(st.sampled_from([1, 1, 2]))
            entries = [{"v": wire.PROTOCOL_VERSION, "epoch": epoch, **fields}]
            entries.append(entries[0] | {"wid": draw(st.sampled_from(["j2", "zz"]))})
            return kind, wire.worker_batch_key("auv0", "j1"), msgpack.packb(
                {"v": wire.PROTOCOL_VERSION, "id": "j1", "reports": entries})
    elif kind == "control":
        fid = draw(st.sampled_from(["a", "b", "evil"]))
        fields = {"run": "r", "k": tick, "fid": fid, "u": draw(num), "posterior": {"j1": 1.0},
                  "x": [draw(num), 0.0, 0.0], "alive": ["j1"], "missing": [],
                  "fallback": False, "rejected": 0}
        key = wire.fusion_control_key("auv0", draw(st.sampled_from([fid, "a"])))
    else:
        fields = {"psi_cmd": draw(num), "run": "r", "k": tick}
        key = wire.heading_cmd_key()
    epoch = draw(st.sampled_from([1, 1, 1, 2]))  # 2: another start of the plant
    return kind, key, msgpack.packb({"v": wire.PROTOCOL_VERSION, "epoch": epoch, **fields})


@fuzz(N_SERVICES)
@given(st.data())
def test_services_never_die_of_range_violations_or_finite_extremes(data: st.DataObject) -> None:
    """The services' own handlers, fed finite extremes and out-of-range values on every field
    they read, beside the real loop's messages: none raises, and everything a service
    publishes (the worker's reports, fusion's controls) is within the ranges."""
    from conftest import plausible_report

    if not LOOP:
        LOOP.append(Loop())
    loop = LOOP[0]
    EXAMPLES["services"] += 1
    k = loop.k
    real = wire.Measurement(run="r", epoch=1, k=k, t=0.1 * k, z=0.5, u_applied=0.0, psi_cmd=0.0)
    batch = [("measurement", wire.measurement_key(), real.encode()),
             ("report", wire.worker_report_key("auv0", "j1"),
              plausible_report(loop.sc, "j1", k, run="r").encode())]
    batch += [data.draw(service_messages(k)) for _ in range(data.draw(st.integers(1, 6)))]
    order = data.draw(st.permutations(batch))
    now = time.monotonic()
    for kind, key, payload in order:
        if kind == "measurement":
            loop.fusion.on_measurement(payload, now)
            for m in loop.worker.accept([payload]):
                loop.worker.on_measurement(m)
        elif kind == "report":
            loop.fusion.on_report(key, payload, now)
        elif kind == "batch":
            loop.fusion.on_batch(key, payload, now)
        elif kind == "control":
            from pac.bus import BusSample
            loop.plant.accept(BusSample(key, payload), k)
        else:
            loop.plant.apply_heading_commands([payload])
    while loop.fusion.poll(now + 1.0) is not None:
        pass
    for key, payload in loop.published:
        parsed = wire.parse_key(key)
        if parsed.kind in (wire.KeyKind.WORKER_REPORT, wire.KeyKind.FUSION_CONTROL):
            wire.decode_any(key, payload, run="r")  # valid, and ...
            msg = wire.DECODERS[parsed.kind](payload, bounds=loop.bounds)  # ... within range
            assert msg is not None
    loop.published.clear()
    counts: collections.Counter[str] = collections.Counter()
    for counter in (loop.fusion.rejects, loop.plant.rejects, loop.worker.rejects):
        counts.update(counter.snapshot())
    OUTCOMES.update(counts - loop.counted)  # what this example added
    loop.counted = counts
    loop.k = min(k + 1, loop.sc.steps + 500)


# ----------------------------------------------------------------------------- the budget


def test_zz_case_count_and_coverage() -> None:
    """Runs last (pytest keeps file order): the examples really run add up to the budget, and
    the fuzzers reached every rejection reason and accepted payloads too."""
    ran = set(EXAMPLES)
    every = {"random_bytes", "arbitrary_msgpack", "round_trip", "mutation", "construct", "huge",
             "claims", "deep", "keys", "decode_any", "services"}
    if ran != every:
        pytest.skip(f"only part of the module ran ({sorted(ran)}): no budget to check")
    total = sum(EXAMPLES.values())
    print(f"\nfuzz: {total} generated cases {dict(EXAMPLES)}; outcomes {dict(OUTCOMES)}; "
          f"slowest decode {PEAK['seconds'] * 1e3:.1f} ms, largest allocation "
          f"{PEAK['bytes'] / 2**20:.2f} MiB")
    assert total >= 10_000, EXAMPLES
    # rate (the plant's command bucket, fusion's state queries) and output (a service's own
    # output out of range) need more than a few messages: tests/unit/test_robustness.py has them
    missing = {r.value for r in RejectReason} - set(OUTCOMES) - {"rate", "output"}
    assert not missing, f"no case was rejected for {missing}"
    assert OUTCOMES["accepted"] > 1000 and OUTCOMES["key_ok"] > 100, OUTCOMES
