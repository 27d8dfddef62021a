"""Wire protocol (pac.wire, docs/protocol.md): round trips, strict validation, keys."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from wire_strategies import (
    bank_snapshots,
    banks,
    epochs,
    estimates,
    finite,
    ids,
    measured,
    posteriors,
    runs,
    states,
    ticks,
)

from pac import wire
from pac.wire import RejectReason, WireError

RUN = "run-1"


def measurement() -> wire.Measurement:
    return wire.Measurement(run=RUN, epoch=1, k=7, t=0.7, z=1.25, u_applied=-0.5, psi_cmd=10.0)


def truth() -> wire.Truth:
    return wire.Truth(run=RUN, epoch=1, k=7, t=0.7, x=(1.0, 0.1, -0.01),
                      theta={"J": 2560.0, "C": 150.0})


def worker_report() -> wire.WorkerReport:
    P = [[0.1, 0.01, 0.0], [0.01, 0.2, 0.003], [0.0, 0.003, 0.3]]
    return wire.WorkerReport(run=RUN, epoch=1, k=7, wid="j1", theta={"J": 2560.0, "C": 150.0},
                             loglik=-1.5, u=0.25, x=(1.0, 0.1, -0.01), P=P)


def fusion_control() -> wire.FusionControl:
    return wire.FusionControl(run=RUN, epoch=1, k=7, fid="a", u=0.25,
                              posterior={"j1": 0.7, "j2": 0.2, "j3": 0.1},
                              x=(1.0, 0.1, -0.01), alive=("j1", "j2", "j3"), missing=("j4",),
                              fallback=False, rejected=2)


def fusion_state() -> wire.FusionState:
    return wire.FusionState(run=RUN, epoch=1, k=7, fid="a", x=(1.0, 0.1, -0.01),
                            P=np.diag([0.1, 0.2, 0.3]), posterior={"j1": 0.5, "j2": 0.5})


def bank() -> wire.Bank:
    m1 = wire.BankSlot(id="m1", theta={"J": 3840.0, "C": 150.0})
    return wire.Bank(run=RUN, epoch=1,
        k=7, fid="a", slots=(m1, wire.BankSlot(id="j2", theta={"J": 5120.0, "C": 150.0})),
                     leader=1, streak=0, added=1, move=wire.BankMove(
                         k=6, kind="extend", index=0, added=m1,
                         retired=wire.BankSlot(id="j1", theta={"J": 2560.0, "C": 150.0})))


def heading_command() -> wire.HeadingCommand:
    return wire.HeadingCommand(psi_cmd=-10.0, run=RUN, t=3.0, k=30)


# name -> (factory, decoder)
MESSAGES: dict[str, tuple[Callable[[], Any], Callable[..., Any]]] = {
    "Measurement": (measurement, wire.decode_measurement),
    "Truth": (truth, wire.decode_truth),
    "WorkerReport": (worker_report, wire.decode_worker_report),
    "FusionControl": (fusion_control, wire.decode_fusion_control),
    "FusionState": (fusion_state, wire.decode_fusion_state),
    "HeadingCommand": (heading_command, wire.decode_heading_command),
    "Bank": (bank, wire.decode_bank),
}
REQUIRED = {
    "Measurement": ["v", "run", "epoch", "k", "t", "z", "u_applied", "psi_cmd"],
    "Truth": ["v", "run", "epoch", "k", "t", "x", "theta"],
    "WorkerReport": ["v", "run", "epoch", "k", "wid", "theta", "loglik", "u", "x", "P"],
    "FusionControl": ["v", "run", "epoch", "k", "fid", "u", "posterior", "x", "alive", "missing",
                      "fallback", "rejected"],
    "FusionState": ["v", "run", "epoch", "k", "fid", "x", "P", "posterior"],
    "HeadingCommand": ["v", "psi_cmd"],
    "Bank": ["v", "run", "epoch", "k", "fid", "slots", "leader", "streak", "added"],
}
FLOATS = {
    "Measurement": ["t", "z", "u_applied", "psi_cmd"],
    "Truth": ["t"],
    "WorkerReport": ["loglik", "u"],
    "FusionControl": ["u"],
    "FusionState": [],
    "HeadingCommand": ["psi_cmd", "t"],
    "Bank": [],
}
VECTORS = {name: ["x"] for name in ("Truth", "WorkerReport", "FusionControl", "FusionState")}
INTS = {name: ["k"] for name in MESSAGES} | {"FusionControl": ["k", "rejected"],
                                              "Bank": ["k", "leader", "streak", "added"]}
CASES_REQUIRED = [(n, f) for n, fs in REQUIRED.items() for f in fs]
CASES_FLOAT = [(n, f) for n, fs in FLOATS.items() for f in fs]
CASES_VECTOR = [(n, f) for n, fs in VECTORS.items() for f in fs]
CASES_INT = [(n, f) for n, fs in INTS.items() for f in fs]
CASES_ALL_FIELDS = [(n, f) for n, fs in REQUIRED.items() for f in fs if f != "v"] + [
    ("HeadingCommand", "run"), ("HeadingCommand", "t"), ("HeadingCommand", "k")]


def as_map(name: str) -> dict[str, Any]:
    factory, _ = MESSAGES[name]
    out: dict[str, Any] = msgpack.unpackb(factory().encode())
    return out


def reject(name: str, m: Any, **kw: Any) -> WireError:
    """Decode the packed ``m`` with the decoder of ``name``; return the WireError raised."""
    _, decoder = MESSAGES[name]
    with pytest.raises(WireError) as info:
        decoder(msgpack.packb(m, use_bin_type=True), **kw)
    return info.value


# ------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("name", MESSAGES)
def test_round_trip(name: str) -> None:
    factory, decoder = MESSAGES[name]
    msg = factory()
    payload = msg.encode()
    back = decoder(payload, run=RUN)
    assert back == msg
    assert back.encode() == payload
    assert type(back).__name__ == name
    assert msgpack.unpackb(payload)["v"] == wire.PROTOCOL_VERSION


def test_encoding_is_a_plain_msgpack_map_with_documented_layout() -> None:
    # docs/protocol.md: P is 3 nested rows, x a 3-array, maps keyed by str, floats as float64
    m = msgpack.unpackb(worker_report().encode())
    assert list(m) == ["v", "run", "epoch", "k", "wid", "theta", "loglik", "u", "x", "P"]
    assert m["P"] == [[0.1, 0.01, 0.0], [0.01, 0.2, 0.003], [0.0, 0.003, 0.3]]
    assert m["theta"] == {"J": 2560.0, "C": 150.0}
    assert worker_report().encode()[0] == 0x8a  # fixmap of 10 entries
    assert b"\xcb" in worker_report().encode()  # float64 marker


def test_heading_command_optional_fields_are_omitted_and_default_none() -> None:
    payload = wire.HeadingCommand(psi_cmd=5.0).encode()
    assert msgpack.unpackb(payload) == {"v": 5, "psi_cmd": 5.0}
    msg = wire.decode_heading_command(payload, run="any-run")  # no run field: accepted
    assert (msg.run, msg.t, msg.k) == (None, None, None)
    assert msg.psi_cmd == 5.0


def test_ints_and_float32_are_accepted_for_float_fields() -> None:
    # a client in another language may pack 1.0 as int 1 or use float32
    m = as_map("Measurement") | {"z": 1, "t": 0}
    msg = wire.decode_measurement(msgpack.packb(m))
    assert msg.z == 1.0 and isinstance(msg.z, float) and isinstance(msg.t, float)
    m32 = as_map("Measurement")
    msg32 = wire.decode_measurement(msgpack.packb(m32, use_single_float=True))
    assert msg32.z == pytest.approx(1.25) and msg32.psi_cmd == 10.0


def test_unknown_fields_are_ignored() -> None:
    m = as_map("Measurement") | {"extra": [1, "two", {"three": 3.0}]}
    assert wire.decode_measurement(msgpack.packb(m)) == measurement()


def test_numpy_inputs_are_normalized_on_construction() -> None:
    r = wire.WorkerReport(run=RUN, epoch=1, k=np.int64(3), wid="j2", theta={"J": np.float32(2.5)},
                          loglik=np.float64(-2.0), u=np.float32(0.5), x=np.array([1.0, 2, 3]),
                          P=np.eye(3))
    assert r.k == 3 and type(r.k) is int
    assert r.x == (1.0, 2.0, 3.0) and r.P[1] == (0.0, 1.0, 0.0)
    assert type(r.u) is float and r.theta == {"J": 2.5}
    assert wire.decode_worker_report(r.encode()) == r


def test_messages_are_frozen_and_hashable() -> None:
    msg = fusion_control()
    with pytest.raises(AttributeError):
        msg.u = 1.0  # type: ignore[misc]
    assert hash(msg) == hash(fusion_control())


# ----------------------------------------------------------------------- field validation


@pytest.mark.parametrize(("name", "fld"), CASES_REQUIRED)
def test_missing_field_is_named(name: str, fld: str) -> None:
    m = as_map(name)
    del m[fld]
    err = reject(name, m)
    assert err.reason is RejectReason.MISSING
    assert f"{name}.{fld}" in str(err) and err.field == f"{name}.{fld}"


@pytest.mark.parametrize(("name", "fld"), CASES_ALL_FIELDS)
def test_wrong_type_is_named(name: str, fld: str) -> None:
    m = as_map(name)
    bad: Any = 12345 if isinstance(m.get(fld), str) or fld == "run" else "bogus"
    m[fld] = bad
    err = reject(name, m)
    assert err.reason is RejectReason.TYPE
    assert f"{name}.{fld}" in str(err)
    assert repr(bad) in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_FLOAT)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_float_is_named(name: str, fld: str, value: float) -> None:
    m = as_map(name) | {fld: value}
    err = reject(name, m)
    assert err.reason is RejectReason.NONFINITE
    assert f"{name}.{fld}" in str(err) and repr(value) in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_VECTOR)
@pytest.mark.parametrize("value", [math.nan, math.inf])
@pytest.mark.parametrize("index", [0, 2])
def test_non_finite_vector_entry_is_named(name: str, fld: str, value: float,
                                          index: int) -> None:
    m = as_map(name)
    m[fld][index] = value
    err = reject(name, m)
    assert err.reason is RejectReason.NONFINITE
    assert f"{name}.{fld}[{index}]" in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_FLOAT + CASES_INT)
def test_bool_is_not_a_number(name: str, fld: str) -> None:
    err = reject(name, as_map(name) | {fld: True})
    assert err.reason is RejectReason.TYPE
    assert f"{name}.{fld}" in str(err) and "True" in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_INT)
def test_float_is_not_an_int(name: str, fld: str) -> None:
    err = reject(name, as_map(name) | {fld: 7.0})
    assert err.reason is RejectReason.TYPE and f"{name}.{fld}" in str(err)


@pytest.mark.parametrize("name", [n for n in MESSAGES if n != "HeadingCommand"])
@pytest.mark.parametrize("k", [-1, wire.MAX_TICK + 1, 2**64 - 1])
def test_tick_out_of_range(name: str, k: int) -> None:
    err = reject(name, as_map(name) | {"k": k})
    assert err.reason is RejectReason.RANGE and f"{name}.k" in str(err) and str(k) in str(err)


@pytest.mark.parametrize("name", MESSAGES)
@pytest.mark.parametrize("v", [0, 1, 2, 3, 4, 6, 999])
def test_unknown_version(name: str, v: int) -> None:
    err = reject(name, as_map(name) | {"v": v})
    assert err.reason is RejectReason.VERSION
    assert f"{name}.v" in str(err) and str(v) in str(err)


@pytest.mark.parametrize("name", MESSAGES)
def test_version_is_checked_before_other_fields(name: str) -> None:
    # a future version may change fields: the error must say "version", not "missing"
    err = reject(name, {"v": 6, "something": "else"})
    assert err.reason is RejectReason.VERSION


@pytest.mark.parametrize("name", MESSAGES)
def test_wrong_run(name: str) -> None:
    err = reject(name, as_map(name), run="other-run")
    assert err.reason is RejectReason.RUN
    assert f"{name}.run" in str(err) and "'other-run'" in str(err) and repr(RUN) in str(err)


@pytest.mark.parametrize("name", [n for n in MESSAGES if n != "HeadingCommand"])
def test_wrong_expected_tick(name: str) -> None:
    err = reject(name, as_map(name), k=8)
    assert err.reason is RejectReason.MISMATCH and f"{name}.k" in str(err)


@pytest.mark.parametrize(("name", "kw"), [("WorkerReport", {"wid": "j9"}),
                                          ("FusionControl", {"fid": "b"}),
                                          ("FusionState", {"fid": "b"}),
                                          ("Bank", {"fid": "b"})])
def test_id_must_match_the_key(name: str, kw: dict[str, str]) -> None:
    err = reject(name, as_map(name), **kw)
    assert err.reason is RejectReason.MISMATCH
    ((fld, expected),) = kw.items()
    assert f"{name}.{fld}" in str(err) and repr(expected) in str(err)


@pytest.mark.parametrize("run", ["", "has space", "x" * 129, "é"])
def test_bad_run_id_syntax(run: str) -> None:
    err = reject("Measurement", as_map("Measurement") | {"run": run})
    assert err.reason is RejectReason.RANGE and "Measurement.run" in str(err)


@pytest.mark.parametrize(
    "wid", ["", "a/b", "*", "**", "$x", "-lead", ".dot", "_lead", "a.b", "x" * 33, "a b"])
def test_bad_worker_id(wid: str) -> None:
    err = reject("WorkerReport", as_map("WorkerReport") | {"wid": wid})
    assert err.reason is RejectReason.RANGE and "WorkerReport.wid" in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_VECTOR)
@pytest.mark.parametrize("value", [[], [0.5] * (wire.MAX_STATES + 1)])
def test_vector_length(name: str, fld: str, value: list[float]) -> None:
    err = reject(name, as_map(name) | {fld: value})
    assert err.reason is RejectReason.RANGE and f"{name}.{fld}" in str(err)


@pytest.mark.parametrize(("name", "fld"), CASES_VECTOR)
@pytest.mark.parametrize("n", [1, 2, 4, 5])
def test_a_receiver_takes_vectors_of_its_models_n_alone(name: str, fld: str, n: int) -> None:
    """Any n is a message (docs/protocol.md §4.1); a service's bounds hold its model's n = 3
    here, so an n-vector with its n × n covariance is refused by the service, naming x."""
    m = as_map(name) | {fld: [0.5] * n}
    if "P" in m:
        m["P"] = np.eye(n).tolist()
    _, decoder = MESSAGES[name]
    assert len(decoder(msgpack.packb(m)).x) == n  # an observer (no bounds) takes it
    err = reject(name, m, bounds=wire.Bounds(n=3))
    assert err.reason is RejectReason.RANGE and f"{name}.{fld}" in str(err)
    assert "expected 3 entries" in str(err)


@pytest.mark.parametrize("name", ["WorkerReport", "FusionState"])
def test_covariance_is_as_large_as_the_state(name: str) -> None:
    err = reject(name, as_map(name) | {"P": np.eye(2).tolist()})
    assert err.reason is RejectReason.RANGE and f"{name}.P" in str(err)
    assert "expected 3 rows" in str(err)


@pytest.mark.parametrize("name", ["WorkerReport", "FusionState"])
def test_covariance_rules(name: str) -> None:
    base = as_map(name)
    flat = [e for row in base["P"] for e in row]
    err = reject(name, base | {"P": flat})  # flat 9 is not the chosen layout
    assert err.reason is RejectReason.TYPE and f"{name}.P[0]" in str(err)
    asym = [list(r) for r in base["P"]]
    asym[0][2] = 0.05
    err = reject(name, base | {"P": asym})
    assert err.reason is RejectReason.RANGE and f"{name}.P[0][2]" in str(err)
    neg = [list(r) for r in base["P"]]
    neg[1][1] = -0.1
    err = reject(name, base | {"P": neg})
    assert err.reason is RejectReason.RANGE and f"{name}.P[1][1]" in str(err)
    nan = [list(r) for r in base["P"]]
    nan[2][1] = math.nan
    err = reject(name, base | {"P": nan})
    assert err.reason is RejectReason.NONFINITE and f"{name}.P[2][1]" in str(err)
    short = [list(r) for r in base["P"]]
    short[1] = short[1][:2]
    err = reject(name, base | {"P": short})
    assert err.reason is RejectReason.RANGE and f"{name}.P[1]" in str(err)


def test_covariance_tolerates_rounding_asymmetry() -> None:
    # a Kalman update (I - KH)P is symmetric only to rounding; 1e-12 relative must pass
    P = [[1.0, 0.5, 0.25], [0.5 * (1 + 1e-12), 1.0, 0.1], [0.25, 0.1, 1.0]]
    r = wire.WorkerReport(run=RUN, epoch=1, k=0, wid="j1", theta={"J": 1.0}, loglik=0.0, u=0.0,
                          x=(0.0, 0.0, 0.0), P=P)
    assert r.P[1][0] == P[1][0]


@pytest.mark.parametrize("name", ["FusionControl", "FusionState"])
@pytest.mark.parametrize(("posterior", "where"), [
    ({"j1": 1.5, "j2": -0.5}, "posterior['j1']"),
    ({"j1": -0.1, "j2": 1.1}, "posterior['j1']"),
    ({"j1": 0.5, "j2": 0.4}, "posterior"),
    ({"j1": math.nan}, "posterior['j1']"),
    ({"j1": True}, "posterior['j1']"),
    ({"bad/id": 1.0}, "posterior key"),
])
def test_posterior_rules(name: str, posterior: dict[str, Any], where: str) -> None:
    err = reject(name, as_map(name) | {"posterior": posterior})
    assert f"{name}.{where}" in str(err)


def test_empty_posterior_is_allowed_for_fallback() -> None:
    msg = wire.FusionControl(run=RUN, epoch=1, k=3, fid="a", u=0.0, posterior={}, x=(0.0, 0.0, 0.0),
                             alive=(), missing=("j1", "j2"), fallback=True, rejected=0)
    assert wire.decode_fusion_control(msg.encode()) == msg


@pytest.mark.parametrize(("theta", "where"), [
    ({}, "theta"),
    ({"J": "big"}, "theta['J']"),
    ({"J": math.inf}, "theta['J']"),
    ({"1J": 2.0}, "theta key"),
    ({f"p{i}": 1.0 for i in range(wire.MAX_THETA + 1)}, "theta"),
])
def test_theta_rules(theta: dict[str, Any], where: str) -> None:
    err = reject("WorkerReport", as_map("WorkerReport") | {"theta": theta})
    assert f"WorkerReport.{where}" in str(err)


@pytest.mark.parametrize("fld", ["alive", "missing"])
@pytest.mark.parametrize("value", [["j1", "j1"], ["ok", "no/slash"], [3]])
def test_id_lists(fld: str, value: list[Any]) -> None:
    err = reject("FusionControl", as_map("FusionControl") | {fld: value})
    assert f"FusionControl.{fld}" in str(err)


def test_fallback_must_be_bool() -> None:
    err = reject("FusionControl", as_map("FusionControl") | {"fallback": 1})
    assert err.reason is RejectReason.TYPE and "FusionControl.fallback" in str(err)


def test_truth_theta_is_a_map_of_parameter_names() -> None:
    err = reject("Truth", as_map("Truth") | {"theta": {"2J": 1.0}})
    assert err.reason is RejectReason.RANGE and "Truth.theta" in str(err)
    err = reject("Truth", as_map("Truth") | {"theta": {}})
    assert err.reason is RejectReason.RANGE and "Truth.theta" in str(err)


def test_construction_validates_like_decoding() -> None:
    # a sender cannot build (hence publish) a message the receivers would reject
    with pytest.raises(WireError, match=r"Measurement\.z.*nan"):
        wire.Measurement(run=RUN, epoch=1, k=0, t=0.0, z=math.nan, u_applied=0.0, psi_cmd=0.0)
    with pytest.raises(WireError, match=r"WorkerReport\.P\[0\]\[1\]"):
        wire.WorkerReport(run=RUN, epoch=1, k=0, wid="j1", theta={"J": 1.0}, loglik=0.0, u=0.0,
                          x=(0.0, 0.0, 0.0), P=[[1, 2, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(TypeError):  # the version is the encoding's, not an argument
        wire.HeadingCommand(psi_cmd=0.0, v=1)  # type: ignore[call-arg]


# ------------------------------------------------------------------------ payload level


@pytest.mark.parametrize("name", MESSAGES)
def test_oversize_payload(name: str) -> None:
    _, decoder = MESSAGES[name]
    big = msgpack.packb(as_map(name) | {"pad": "x" * wire.MAX_PAYLOAD_BYTES})
    with pytest.raises(WireError) as info:
        decoder(big)
    assert info.value.reason is RejectReason.SIZE
    assert str(wire.MAX_PAYLOAD_BYTES) in str(info.value)


def test_largest_legal_message_fits_the_size_cap() -> None:
    # worst case: 256 hypotheses with 32-char ids (the longest, pac.core.checks.ID_PATTERN)
    # in posterior, alive and missing
    wids = [f"{i:03d}" + "w" * 29 for i in range(2 * wire.MAX_ENTRIES)]
    msg = wire.FusionControl(run="r" * 128, epoch=1, k=wire.MAX_TICK, fid="f" * 32, u=1.0,
                             posterior={w: 1.0 / 256 for w in wids[:256]}, x=(0.0, 0.0, 0.0),
                             alive=wids[:256], missing=wids[256:], fallback=False,
                             rejected=2**63 - 1)
    payload = msg.encode()
    assert 20_000 < len(payload) < wire.MAX_PAYLOAD_BYTES
    assert wire.decode_fusion_control(payload) == msg


def test_alive_and_missing_are_disjoint() -> None:
    err = reject("FusionControl", as_map("FusionControl") | {"missing": ["j1"]})
    assert err.reason is RejectReason.RANGE and "FusionControl.missing" in str(err)


@pytest.mark.parametrize("payload", [
    msgpack.packb([1, 2, 3]), msgpack.packb("str"), msgpack.packb(None), msgpack.packb(5),
])
def test_not_a_map(payload: bytes) -> None:
    with pytest.raises(WireError) as info:
        wire.decode_measurement(payload)
    assert info.value.reason is RejectReason.NOT_MAP and "Measurement" in str(info.value)


@pytest.mark.parametrize("payload", [
    b"", b"\xc1", b"\x81\xa1v", msgpack.packb({"v": 1}) + b"\x00", b"\xa2\xff\xfe",
    b"\x91" * 5000, msgpack.packb({1: 2}), msgpack.packb({"v": 1})[:-1],
])
def test_bad_msgpack(payload: bytes) -> None:
    with pytest.raises(WireError) as info:
        wire.decode_truth(payload)
    assert info.value.reason in (RejectReason.MSGPACK, RejectReason.NOT_MAP)
    assert "Truth" in str(info.value)


def test_duplicate_keys_are_rejected() -> None:
    m = as_map("Measurement")
    body = b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in m.items())
    payload = bytes([0x80 | (len(m) + 1)]) + body + msgpack.packb("z") + msgpack.packb(99.0)
    with pytest.raises(WireError, match="duplicate key") as info:
        wire.decode_measurement(payload)
    assert info.value.reason is RejectReason.NOT_MAP


@pytest.mark.parametrize("value", [b"bytes", msgpack.ExtType(5, b"\x00"),
                                   msgpack.Timestamp(0, 0)])
def test_unsupported_msgpack_types_anywhere(value: Any) -> None:
    for m in (as_map("Measurement") | {"z": value}, as_map("Measurement") | {"extra": [value]}):
        with pytest.raises(WireError, match="unsupported msgpack type") as info:
            wire.decode_measurement(msgpack.packb(m, use_bin_type=True, datetime=False))
        assert info.value.reason is RejectReason.TYPE


def test_nesting_depth_is_bounded() -> None:
    deep: Any = 1.0
    for _ in range(wire.MAX_DEPTH + 2):
        deep = [deep]
    with pytest.raises(WireError, match="nesting"):
        wire.decode_measurement(msgpack.packb(as_map("Measurement") | {"extra": deep}))


def test_non_bytes_payload() -> None:
    with pytest.raises(WireError) as info:
        wire.decode_measurement("not bytes")  # type: ignore[arg-type]
    assert info.value.reason is RejectReason.SIZE


def test_long_values_are_truncated_in_messages() -> None:
    err = reject("Measurement", as_map("Measurement") | {"z": "q" * 5000})
    assert len(str(err)) < 200 and "..." in str(err)


# ------------------------------------------------------------------- try_decode, counter


def test_try_decode_counts_and_never_raises_for_bad_payloads() -> None:
    counter = wire.RejectCounter()
    good = measurement().encode()
    assert wire.try_decode(wire.decode_measurement, good, counter, run=RUN) == measurement()
    assert wire.try_decode(wire.decode_measurement, b"\xc1", counter) is None
    assert wire.try_decode(wire.decode_measurement, good, counter, run="other") is None
    assert wire.try_decode(wire.decode_measurement, good, counter, run="other") is None
    assert counter.total == 3
    assert counter.count(RejectReason.RUN) == 2 and counter.count(RejectReason.MSGPACK) == 1
    assert counter.snapshot() == {"run": 2, "msgpack": 1}
    assert counter.last is not None and "Measurement.run" in counter.last
    assert wire.try_decode(wire.decode_measurement, b"\xc1") is None  # counter optional
    with pytest.raises(TypeError):  # a programming error is not swallowed
        wire.try_decode(wire.decode_measurement, good, counter, wid="j1")


def test_decode_many_keeps_the_valid_ones_in_order() -> None:
    counter = wire.RejectCounter()
    a, b = fusion_state(), wire.FusionState(run=RUN, epoch=1, k=9, fid="b", x=(0.0, 0.0, 0.0),
                                            P=np.eye(3), posterior={"j1": 1.0})
    got = wire.decode_many(wire.decode_fusion_state, [a.encode(), b"junk", b.encode()],
                           counter, run=RUN)
    assert got == [a, b] and counter.total == 1


def test_decode_any_uses_the_key() -> None:
    r = worker_report()
    key = wire.worker_report_key("auv0", "j1")
    assert wire.decode_any(key, r.encode(), run=RUN) == r
    with pytest.raises(WireError) as info:
        wire.decode_any(wire.worker_report_key("auv0", "j2"), r.encode())
    assert info.value.reason is RejectReason.MISMATCH
    assert wire.decode_any(wire.measurement_key(), measurement().encode()) == measurement()
    with pytest.raises(WireError):
        wire.decode_any(wire.alive_key("auv0", "worker", "j1"), b"")


# ------------------------------------------------------------------------------ keys


def test_keys_match_design_section_7() -> None:
    assert wire.measurement_key() == "pac/auv0/plant/measurement"
    assert wire.truth_key("auv1") == "pac/auv1/plant/truth"
    assert wire.worker_report_key("auv0", "j1") == "pac/auv0/worker/j1/report"
    assert wire.fusion_control_key("auv0", "a") == "pac/auv0/fusion/a/control"
    assert wire.fusion_state_key("auv0", "a") == "pac/auv0/fusion/a/state"
    assert wire.alive_key("auv0", "worker", "j1") == "pac/auv0/alive/worker/j1"
    assert wire.heading_cmd_key() == "pac/auv0/cmd/heading"
    assert wire.worker_reports_expr() == "pac/auv0/worker/*/report"
    assert wire.fusion_controls_expr() == "pac/auv0/fusion/*/control"
    assert wire.fusion_states_expr() == "pac/auv0/fusion/*/state"
    assert wire.alive_expr() == "pac/auv0/alive/**"
    assert wire.alive_expr("auv0", "worker") == "pac/auv0/alive/worker/*"
    assert wire.vehicle_expr() == "pac/auv0/**"


def test_parse_keys() -> None:
    assert wire.wid_from_report_key("pac/auv0/worker/j3/report") == "j3"
    assert wire.fid_from_control_key("pac/auv0/fusion/b/control") == "b"
    assert wire.fid_from_state_key("pac/auv0/fusion/b/state") == "b"
    p = wire.parse_key(wire.fusion_bank_key("auv0", "b"))
    assert (p.kind, p.id) == (wire.KeyKind.FUSION_BANK, "b")
    assert wire.fusion_banks_expr() == "pac/auv0/fusion/*/bank"
    assert wire.parse_alive_key("pac/auv0/alive/fusion/a") == ("fusion", "a")
    p = wire.parse_key("pac/auv7/plant/measurement")
    assert (p.vehicle, p.kind, p.id) == ("auv7", wire.KeyKind.MEASUREMENT, None)


@pytest.mark.parametrize("key", [
    "pac/auv0/worker/*/report", "pac/auv0/worker/j1", "pac/auv0/fusion/a/bogus",
    "other/auv0/plant/measurement", "pac/auv0", "pac/auv0/plant/measurement/extra",
    "pac/auv0/alive/worker", "pac//plant/truth", "",
])
def test_parse_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(WireError) as info:
        wire.parse_key(key)
    assert info.value.reason is RejectReason.KEY and repr(key)[:20] in str(info.value)


def test_parse_checks_kind() -> None:
    with pytest.raises(WireError, match="worker_report"):
        wire.wid_from_report_key("pac/auv0/fusion/a/control")


@pytest.mark.parametrize("bad", ["a/b", "*", "", "x y", "$"])
def test_key_builders_reject_bad_ids(bad: str) -> None:
    with pytest.raises(WireError):
        wire.worker_report_key("auv0", bad)
    with pytest.raises(WireError):
        wire.alive_key(bad, "worker", "j1")


# ------------------------------------------------------------------- property tests



thetas = st.dictionaries(st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,7}", fullmatch=True), finite,
                         min_size=1, max_size=4)
messages = st.one_of(
    st.builds(wire.Measurement, run=runs, epoch=epochs,
        k=ticks, t=finite, z=measured, u_applied=finite,
              psi_cmd=finite),
    st.builds(wire.Truth, run=runs, epoch=epochs, k=ticks, t=finite, x=states, theta=thetas),
    estimates().flatmap(lambda e: st.builds(
        wire.WorkerReport, run=runs, epoch=epochs, k=ticks, wid=ids, theta=thetas,
        loglik=finite, u=finite, x=st.just(e[0]), P=st.just(e[1]))),
    st.builds(wire.FusionControl, run=runs, epoch=epochs,
        k=ticks, fid=ids, u=finite, posterior=posteriors(),
              x=states, alive=st.lists(ids.map(lambda s: "a" + s[:15]), unique=True, max_size=6),
              missing=st.lists(ids.map(lambda s: "m" + s[:15]), unique=True, max_size=6),
              fallback=st.booleans(),
              rejected=st.integers(0, 2**40)),
    estimates().flatmap(lambda e: st.builds(
        wire.FusionState, run=runs, epoch=epochs, k=ticks, fid=ids, x=st.just(e[0]),
        P=st.just(e[1]), posterior=posteriors(), bank=st.none() | bank_snapshots())),
    st.builds(wire.HeadingCommand, psi_cmd=finite, run=st.none() | runs,
              t=st.none() | finite, k=st.none() | ticks),
    banks(),
)
DECODER_OF = {cls: dec for cls, dec in ((type(f()), d) for f, d in MESSAGES.values())}


@pytest.mark.slow  # several seconds: in `make test`, not `make test-fast`
@given(messages)
def test_property_round_trip(msg: Any) -> None:
    payload = msg.encode()
    back = DECODER_OF[type(msg)](payload)
    assert back == msg
    assert back.encode() == payload


@given(st.binary(max_size=512))
def test_property_random_bytes_raise_only_wire_error(payload: bytes) -> None:
    for _, decoder in MESSAGES.values():
        try:
            decoder(payload)
        except WireError:
            pass


plain = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text()
    | st.binary(max_size=8),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@given(st.sampled_from(sorted(MESSAGES)), st.data())
def test_property_mutated_fields_raise_only_wire_error(name: str, data: st.DataObject) -> None:
    m = as_map(name)
    fld = data.draw(st.sampled_from([*sorted(m), "extra"]))
    m[fld] = data.draw(plain)
    _, decoder = MESSAGES[name]
    try:
        msg = decoder(msgpack.packb(m, use_bin_type=True))
    except WireError as err:
        assert name in str(err)
    else:  # accepted: it must then be a valid message that round-trips
        assert decoder(msg.encode()) == msg


@given(plain)
def test_property_random_structures_raise_only_wire_error(obj: Any) -> None:
    payload = msgpack.packb(obj, use_bin_type=True)
    for _, decoder in MESSAGES.values():
        try:
            decoder(payload)
        except WireError:
            pass


def test_more_than_max_values_is_refused_as_size_and_the_largest_control_is_not() -> None:
    """docs/protocol.md §4.2: at most wire.MAX_VALUES values in all. The largest message a
    loop makes — a FusionControl over 256 hypotheses, each id in posterior, alive (or
    missing), implausible and quarantined — stays far below it; 60 000 empty arrays in
    60 KiB (every array within the per-array limit) are refused as ``size``."""
    ids = [f"h{i}" for i in range(wire.MAX_ENTRIES)]
    big = wire.FusionControl(run="r", epoch=1, k=1, fid="a", u=0.0,
                             posterior={w: 1 / len(ids) for w in ids}, x=(0.0, 0.0, 0.0),
                             alive=tuple(ids), missing=(), fallback=False, rejected=0,
                             implausible={w: 1 for w in ids}, quarantined=tuple(ids))
    assert wire.decode_fusion_control(big.encode()) == big
    heavy = msgpack.packb({"v": 1, "x": [[[]] * 1000] * 60})
    assert len(heavy) < wire.MAX_PAYLOAD_BYTES
    with pytest.raises(WireError, match=f"more than {wire.MAX_VALUES} values") as err:
        wire.decode_measurement(heavy)
    assert err.value.reason is RejectReason.SIZE


def test_the_example_worker_speaks_this_protocol_version() -> None:
    """examples/worker_minimal.py (docs/worker.md) writes its own version number, since it
    uses zenoh and msgpack alone: it must be the one receivers accept."""
    text = (Path(__file__).parents[2] / "examples" / "worker_minimal.py").read_text()
    (found,) = re.findall(r"^PROTOCOL_VERSION = (\d+)$", text, flags=re.MULTILINE)
    assert int(found) == wire.PROTOCOL_VERSION
