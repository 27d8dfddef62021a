"""The Foxglove channels of pac.observe.foxglove: schemas Foxglove decodes, the JSON form of
every protocol message, the derived channels of a synthetic loop (built with pac.wire, so
what the services publish), and the --run filter.

References: the subset of JSON Schema that Foxglove decodes is the one its JSON Schema parser
accepts (tests/foxglove_subset.py); messages are validated with the ``jsonschema`` package,
independent of pac.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from foxglove_subset import foxglove_decodes
from hypothesis import given, settings
from hypothesis import strategies as st
from messages import (
    CTRL_A,
    EYE,
    MEAS,
    MOVE,
    MOVED,
    MOVED_BANK,
    RUN,
    SLOTS,
    TRUTH,
    WIDS,
    V,
    batched,
    control,
    loop,
    moving_loop,
    posterior_at,
    u_of,
)
from wire_strategies import estimates, finite, ids, posteriors, runs, ticks, vec3

from pac import wire
from pac.observe import foxglove
from pac.observe.foxglove import LoopChannels, Out


def validate(out: Out) -> dict[str, Any]:
    """The message's JSON, validated against its channel's schema (as a reader sees both)."""
    data: dict[str, Any] = json.loads(out.data)
    jsonschema.Draft202012Validator(json.loads(out.spec.schema_data)).validate(data)
    return data


# ---------------------------------------------------------------------------------------------
# schemas and the JSON form of the messages


ALL_SPECS = [*foxglove.model_channels().specs, foxglove.FUSION,
             foxglove.MISSED, foxglove.LATENCY, foxglove.ALIVE, foxglove.REJECTED,
             foxglove.posterior_spec(list(WIDS)), foxglove.model_channels().worker_control("j1")]


@pytest.mark.parametrize("cls", [wire.Measurement, wire.Truth, wire.WorkerReport,
                                 wire.FusionControl, wire.FusionState, wire.Bank,
                                 wire.HeadingCommand, wire.Probe, wire.Ready],
                         ids=lambda c: c.__name__)
def test_every_message_schema_is_one_foxglove_decodes(cls: type[Any]) -> None:
    schema = foxglove.message_schema(cls)
    foxglove_decodes(schema)
    assert schema["title"] == f"pac.{cls.__name__}"
    assert set(schema["properties"]) == {"v", *cls.__struct_fields__}
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.topic)
def test_every_derived_schema_is_one_foxglove_decodes(spec: foxglove.ChannelSpec) -> None:
    foxglove_decodes(spec.schema)
    jsonschema.Draft202012Validator.check_schema(spec.schema)
    assert json.loads(spec.schema_data) == spec.schema
    assert spec.schema["title"] == spec.schema_name


def test_the_subset_refuses_what_it_cannot_say() -> None:
    with pytest.raises(ValueError, match="mixed items"):
        foxglove.foxglove_schema({"type": "object", "properties": {"a": {
            "type": "array", "prefixItems": [{"type": "string"}, {"type": "number"}]}}})
    with pytest.raises(ValueError, match="no single type"):
        foxglove.foxglove_schema({"type": "object", "properties": {"a": {
            "anyOf": [{"type": "string"}, {"type": "number"}]}}})
    with pytest.raises(ValueError, match="object"):
        foxglove.foxglove_schema({"type": "array", "items": {"type": "number"}})



def round_trip(msg: wire.Message, key: str) -> None:
    """JSON that validates against the message's schema and decodes to the same message."""
    schema = foxglove.message_schema(type(msg))
    data = json.loads(foxglove.to_json(msg))
    jsonschema.Draft202012Validator(schema).validate(data)
    back = foxglove.from_json(key, data)
    assert type(back) is type(msg) and back.encode() == msg.encode()


@settings(max_examples=30, deadline=None)
@given(run=runs, k=ticks, wid=ids, u=finite, est=estimates(),
       theta=st.dictionaries(st.sampled_from(["J", "C", "T"]), finite, min_size=1))
def test_a_report_round_trips_with_P_flattened(
        run: str, k: int, wid: str, u: float,
        est: tuple[tuple[float, ...], tuple[tuple[float, ...], ...]],
        theta: dict[str, float]) -> None:
    """Any state size n: P flattened to n² entries, rebuilt n × n from its length."""
    x, P = est
    msg = wire.WorkerReport(run=run, epoch=1, k=k, wid=wid, theta=theta, loglik=u, u=u, x=x, P=P)
    data = json.loads(foxglove.to_json(msg))
    assert data["P"] == [v for row in P for v in row]
    round_trip(msg, wire.worker_report_key(V, wid))


@settings(max_examples=30, deadline=None)
@given(run=runs, k=ticks, fid=ids, u=finite, post=posteriors(), x=vec3,
       quarantined=st.lists(ids, unique=True, max_size=2), rejected=st.integers(0, 2**63 - 1))
def test_a_control_round_trips(run: str, k: int, fid: str, u: float, post: dict[str, float],
                               x: tuple[float, float, float], quarantined: list[str],
                               rejected: int) -> None:
    msg = wire.FusionControl(run=run, epoch=1, k=k, fid=fid, u=u, posterior=post, x=x,
                             alive=tuple(post), missing=(), fallback=not post,
                             rejected=rejected, quarantined=tuple(quarantined),
                             implausible=dict.fromkeys(quarantined, 3))
    round_trip(msg, wire.fusion_control_key(V, fid))


def test_the_other_messages_round_trip() -> None:
    """Optional fields absent (omitted, never null) and present."""
    round_trip(wire.HeadingCommand(psi_cmd=-15.0), wire.heading_cmd_key(V))
    round_trip(wire.HeadingCommand(psi_cmd=5.0, run=RUN, t=1.5, k=15), wire.heading_cmd_key(V))
    round_trip(wire.Measurement(run=RUN, epoch=1,
        k=3, t=0.3, z=1.0, u_applied=0.5, psi_cmd=10.0), MEAS)
    round_trip(wire.Truth(run=RUN, epoch=1, k=3, t=0.3, x=(1.0, 0.1, 0.0),
                          theta={"J": 2560.0, "C": 150.0}), TRUTH)
    round_trip(wire.FusionState(run=RUN, epoch=1, k=3, fid="a", x=(1.0, 0.0, 0.0), P=EYE,
                                posterior={"j1": 1.0}), wire.fusion_state_key(V, "a"))
    slots = tuple(wire.BankSlot(id=w, theta={"J": 2560.0 * (i + 1), "C": 150.0})
                  for i, w in enumerate(WIDS))
    round_trip(wire.FusionState(run=RUN, epoch=1, k=3, fid="a", x=(1.0, 0.0, 0.0), P=EYE,
                                posterior={"j1": 1.0}, bank=wire.BankSnapshot(
                                    slots=slots, leader=0, streak=4, added=0)),
               wire.fusion_state_key(V, "a"))
    round_trip(wire.Bank(run=RUN, epoch=1, k=0, fid="a", slots=slots, leader=-1, streak=0, added=0),
               wire.fusion_bank_key(V, "a"))
    round_trip(MOVED_BANK, wire.fusion_bank_key(V, "a"))
    round_trip(wire.Probe(run=RUN, epoch=1, n=2), wire.probe_key(V))
    round_trip(wire.Ready(run=RUN, epoch=1, n=2, role="fusion", id="a", heard=("j1", "j2")),
               wire.ready_key(V, "fusion", "a"))


def test_json_that_is_not_a_message_is_refused() -> None:
    good = json.loads(foxglove.to_json(wire.Probe(run=RUN, epoch=1, n=2)))
    with pytest.raises(wire.WireError) as bad_value:
        foxglove.from_json(wire.probe_key(V), {**good, "n": -1})
    assert bad_value.value.reason is wire.RejectReason.RANGE
    with pytest.raises(wire.WireError):
        foxglove.from_json(wire.probe_key(V), {**good, "bogus": 1})
    with pytest.raises(wire.WireError, match="carries no message"):
        foxglove.from_json(wire.alive_key(V, "worker", "j1"), good)


# ---------------------------------------------------------------------------------------------
# the channels of a loop


def feed(ch: LoopChannels, samples: Iterator[tuple[str, bytes]], t0_ns: int = 10**18,
         dt_ns: int = 1_000_000) -> list[Out]:
    out: list[Out] = []
    for i, (key, payload) in enumerate(samples):
        out += ch.on_sample(t0_ns + i * dt_ns, key, payload)
    return out


def on(outs: list[Out], topic: str) -> list[dict[str, Any]]:
    return [validate(o) for o in outs if o.spec.topic == topic]


def test_the_derived_channels_of_a_loop() -> None:
    """Reference: messages.loop (posterior_at, u_of, the truth's x1 = 0.5 k + 0.01);
    tick 3 has no control, so the plant held u(2) and the verdict of tick 3 is missed."""
    S = 8
    ch = LoopChannels(V)
    outs = feed(ch, loop(S, skip_control=frozenset({3})))
    for o in outs:
        validate(o)
    controlled = [k for k in range(S) if k != 3]
    assert on(outs, "/pac/posterior") == [posterior_at(k) for k in controlled]
    for row in on(outs, "/pac/posterior"):
        assert math.fsum(row.values()) == pytest.approx(1.0, abs=1e-12)
    assert [(d["k"], d["deg"]) for d in on(outs, "/pac/heading/truth")] == [
        (k, 0.5 * k + 0.01) for k in range(S)]
    assert [(d["k"], d["deg"]) for d in on(outs, "/pac/heading/estimate")] == [
        (k, 0.5 * k) for k in controlled]
    assert [d["deg"] for d in on(outs, "/pac/heading/command")] == [10.0] * S
    assert [d["deg"] for d in on(outs, "/pac/heading/measured")] == [0.5 * k for k in range(S)]
    assert [(d["k"], d["V"]) for d in on(outs, "/pac/u")] == [(k, u_of(k)) for k in controlled]
    held = {3: u_of(2)}
    assert [(d["k"], d["V"]) for d in on(outs, "/pac/u/applied")] == [
        (k, held.get(k, u_of(k))) for k in range(S - 1)]
    assert [(d["k"], d["V"]) for d in on(outs, "/pac/u_i/j2")] == [
        (k, 0.1 * k) for k in range(S)]
    assert [(d["k"], d["missed"]) for d in on(outs, "/pac/missed")] == [
        (k, k == 3) for k in range(S - 1)]  # tick S-1 has no next measurement yet
    fusion = on(outs, "/pac/fusion")
    assert all(d["n_alive"] == 4 and not d["fallback"] for d in fusion)
    # control k arrives 6 samples (1 ms each) after measurement k (truth, 4 reports)
    assert [d["ms"] for d in on(outs, "/pac/latency")] == pytest.approx([6.0] * len(controlled))
    assert ch.runs == [RUN] and not ch.ignored
    topics = {o.spec.topic for o in outs}
    assert {MEAS, TRUTH, CTRL_A, *(wire.worker_report_key(V, w) for w in WIDS)} <= topics
    assert {o.spec.kind for o in outs} == {foxglove.KIND_SAMPLE, foxglove.KIND_DERIVED}


def test_a_batch_of_reports_gives_the_channels_of_its_reports_alone() -> None:
    """A loop whose reports come as one batch a tick (docs/protocol.md §6.3.1): each entry on
    its hypothesis's report channel and its derived u_i, the same messages as the loop whose
    reports come alone (but the latency's milliseconds: 3 samples fewer a tick); no channel
    of the batch key."""
    def channels(samples: Iterator[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        return [(o.spec.topic, o.data) for o in feed(LoopChannels(V), samples)
                if o.spec.topic != "/pac/latency"]

    alone, together = channels(loop(6)), channels(batched(loop(6)))
    assert together == alone
    assert not any(topic.endswith("/reports") for topic, _ in together)


def test_a_second_control_of_a_tick_derives_nothing() -> None:
    """Replicas agree: the derived channels take the first control of a tick."""
    ch = LoopChannels(V)
    samples = list(loop(2))
    outs = feed(ch, iter([*samples, (wire.fusion_control_key(V, "b"),
                                     control(1, u_of(1), fid="b"))]))
    assert [o.spec.topic for o in outs[-1:]] == [wire.fusion_control_key(V, "b")]
    assert len(on(outs, "/pac/posterior")) == 2


def test_a_saturated_control_is_applied_not_missed() -> None:
    """With the actuator limit the plant applies clip(u) (reference: pac.core.model.saturate):
    told the limit, or learning it from the clipped tick (a u_applied that is not a hold and is
    smaller than that tick's control of the same sign), the verdict is "applied"."""
    samples = list(loop(4, u_cmd={1: 30.0}, u_max=20.0))
    limited = on(feed(LoopChannels(V, u_max=20.0), iter(samples)), "/pac/missed")
    assert [d["missed"] for d in limited] == [False, False, False]
    learning = LoopChannels(V)
    unlimited = on(feed(learning, iter(samples)), "/pac/missed")
    assert [d["missed"] for d in unlimited] == [False, False, False]
    assert learning.view.u_max == 20.0


def test_rejected_payloads_keep_their_bytes() -> None:
    ch = LoopChannels(V)
    garbage = b"\xc1not msgpack"
    outs = [*ch.on_sample(5, wire.worker_report_key(V, "j1"), garbage),
            *ch.on_sample(6, f"pac/{V}/plant/bogus", b"x"),
            *ch.on_sample(7, wire.measurement_key("auv1"), b"another vehicle")]
    first, second = (validate(o) for o in outs)
    assert [o.spec.topic for o in outs] == [foxglove.REJECTED_TOPIC] * 2
    assert (first["kind"], first["reason"], first["size"]) == ("worker_report", "msgpack",
                                                               len(garbage))
    assert base64.b64decode(first["payload"]) == garbage and "WorkerReport" in first["error"]
    assert (second["kind"], second["reason"]) == ("key", "key")
    big = b"\x00" * (wire.MAX_PAYLOAD_BYTES + 10)
    [o] = ch.on_sample(8, CTRL_A, big)
    data = validate(o)
    assert data["reason"] == "size" and data["size"] == len(big)
    assert len(base64.b64decode(data["payload"])) == foxglove.REJECTED_KEEP_BYTES


def test_liveliness_and_who_is_alive() -> None:
    ch = LoopChannels(V)
    outs: list[Out] = []
    for i, (role, ident, up) in enumerate([("plant", "plant", True), ("worker", "j2", True),
                                           ("worker", "j1", True), ("fusion", "a", True),
                                           ("worker", "j2", False)]):
        outs += ch.on_liveliness(i, wire.alive_key(V, role, ident), up)
    assert [validate(o) for o in outs if o.spec.kind == foxglove.KIND_LIVELINESS] == [
        {"alive": True}] * 4 + [{"alive": False}]
    alive = on(outs, "/pac/alive")
    assert alive[-1] == {"plant": True, "n_worker": 1, "n_fusion": 1, "worker": ["j1"],
                         "fusion": ["a"], "monitor": [], "recorder": []}
    assert [d["n_worker"] for d in alive] == [0, 1, 2, 2, 1]


def test_a_fixed_run_leaves_the_others_out() -> None:
    ch = LoopChannels(V, run="r2")
    outs = feed(ch, iter([*loop(3, run="r1"), *loop(2, run="r2"),
                          (wire.heading_cmd_key(V), wire.HeadingCommand(psi_cmd=5.0).encode())]))
    kept = {validate(o).get("run") for o in outs if o.spec.kind == foxglove.KIND_SAMPLE}
    assert kept == {"r2", None}  # the command has no run
    assert ch.runs == ["r1", "r2"] and ch.ignored == {"r1": 3 * 7}
    assert ch.take_new_runs() == ["r1", "r2"] and ch.take_new_runs() == []
    assert len(on(outs, "/pac/posterior")) == 2


def test_following_the_latest_run() -> None:
    """Without a run every run's messages come out; the derived channels follow the run of
    the latest measurement (a control of the run before derives nothing)."""
    ch = LoopChannels(V)
    first = feed(ch, loop(3, run="r1"))
    assert ch.take_new_runs() == ["r1"]
    straggler = ch.on_sample(1, CTRL_A, control(9, 0.0, run="r1", posterior={"j1": 1.0},
                                                x=(0.0, 0.0, 0.0)))
    second = feed(ch, loop(2, run="r2"), t0_ns=2 * 10**18)
    old = ch.on_sample(3, CTRL_A, control(10, 0.0, run="r1", posterior={"j1": 1.0},
                                          x=(0.0, 0.0, 0.0)))
    assert ch.take_new_runs() == ["r2"]
    assert len(on(first, "/pac/posterior")) == 3 and len(on(straggler, "/pac/posterior")) == 1
    assert [d["run"] for d in on(second, "/pac/u")] == ["r2", "r2"]
    assert [o.spec.topic for o in old] == [CTRL_A]  # recorded, derives nothing


def test_the_channels_of_a_moving_bank() -> None:
    """Reference: messages.moving_loop. The Bank on its key under pac.Bank; /pac/bank/slots the
    slots in force at each tick with their posterior; /pac/bank/move the move once; the
    newcomer's posterior on /pac/posterior from tick 3, valid under that channel's schema
    (registered at tick 0, before m1 existed)."""
    S = 6
    ch = LoopChannels(V)
    outs = feed(ch, moving_loop(S))
    for o in outs:
        validate(o)
    banks = [o for o in outs if o.spec.topic == wire.fusion_bank_key(V, "a")]
    assert [o.spec.schema_name for o in banks] == ["pac.Bank"] * 2
    assert foxglove.from_json(banks[1].spec.topic, json.loads(banks[1].data)) == MOVED_BANK
    slots = on(outs, "/pac/bank/slots")
    assert [d["k"] for d in slots] == list(range(S))
    for d in slots:
        bank = SLOTS if d["k"] <= MOVE.k else MOVED
        assert d["id"] == [s.id for s in bank] and d["J"] == [s.theta["J"] for s in bank]
        assert d["C"] == [150.0] * 4
        assert d["p"] == pytest.approx(list(posterior_at(d["k"]).values()), abs=1e-15)
    assert on(outs, "/pac/bank/move") == [{
        "run": RUN, "k": 2, "kind": "extend", "index": 0, "added": "m1", "added_J": 15360.0,
        "added_C": 150.0, "retired": "j1", "retired_J": 2560.0, "retired_C": 150.0}]
    posterior = on(outs, "/pac/posterior")
    assert [set(d) for d in posterior] == [set(WIDS)] * 3 + [{"m1", *WIDS[1:]}] * 3
    assert ch.view.bank_ids() == ["m1", *WIDS[1:]] and ch.view.rejected_total == 0


def test_the_layout_plots_fields_of_the_channels() -> None:
    """docs/foxglove-layout.json: each series is a field of a channel's schema (the posterior's
    being the built-in scenarios' hypotheses), and the mosaic places every panel."""
    from pac.core import scenario

    layout = json.loads((Path(__file__).parents[2] / "docs" / "foxglove-layout.json")
                        .read_text())
    ids = [h.id for h in scenario.load("sim2").hypotheses]
    assert ids == [h.id for h in scenario.load("sim1").hypotheses]
    schemas = {s.topic: s.schema for s in [*ALL_SPECS[:-2], foxglove.posterior_spec(ids)]}
    paths = {panel: [s["value"] for s in cfg["paths"]]
             for panel, cfg in layout["configById"].items()}
    assert paths == {
        "Plot!posterior": [f"/pac/posterior.{i}" for i in ids],
        "Plot!heading": ["/pac/heading/truth.deg", "/pac/heading/estimate.deg",
                         "/pac/heading/command.deg"]}
    for series in (p for ps in paths.values() for p in ps):
        topic, name = series.split(".", 1)
        assert name in schemas[topic]["properties"], series
    mosaic = layout["layout"]
    assert {mosaic["first"], mosaic["second"]} == set(layout["configById"])


def test_the_live_server_logs_the_moving_banks_channels_under_their_schemas(
        tmp_path: Path) -> None:
    """`pac foxglove`'s sink (pac.cli.foxglove.LiveSink) on its own Foxglove context, which the
    Foxglove SDK writes to MCAP as it would send to a client: an independent reader finds the
    Bank's channel under pac.Bank, the bank's derived channels, and every message valid."""
    import foxglove as sdk
    from mcap.reader import make_reader

    from pac.cli.foxglove import LiveSink

    path = tmp_path / "live.mcap"
    context = sdk.Context()
    writer = sdk.open_mcap(path, context=context)
    sink = LiveSink(context, LoopChannels(V))
    for i, (key, payload) in enumerate(moving_loop(5)):
        sink.add_sample(10**18 + i, key, payload)
    sink.close()
    writer.close()
    with path.open("rb") as f:
        reader = make_reader(f)
        seen: dict[str, str] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                json.loads(message.data))
            seen[channel.topic] = schema.name
    assert seen[wire.fusion_bank_key(V, "a")] == seen[wire.fusion_bank_key(V, "b")] == "pac.Bank"
    assert seen["/pac/bank/slots"] == "pac.BankSlots"
    assert seen["/pac/bank/move"] == "pac.BankMoveDerived"


# ---------------------------------------------------------------------------------------------
# channels named by the model (docs/foxglove.md, "Another model")


def test_the_papers_model_keeps_its_channels() -> None:
    mc = foxglove.model_channels()
    assert [(s.topic, s.schema_name) for s in mc.specs[:4]] == [
        ("/pac/heading/truth", "pac.HeadingTruth"),
        ("/pac/heading/estimate", "pac.HeadingEstimate"),
        ("/pac/heading/command", "pac.HeadingCommand"),
        ("/pac/heading/measured", "pac.HeadingMeasured")]
    assert all("deg" in s.schema["properties"] for s in mc.specs[:4])


def test_the_dc_motors_channels_name_its_states_and_parameters() -> None:
    """Reference: messages.model_loop (x_j = 0.5 k + j, x̂_j = that + 0.25, z = 0.5 k) and the
    DC motor's scenario: states angle [deg], rate [deg/s], θ = (J [kg m^2], b [N m s])."""
    from messages import DC_MOTOR, model_loop

    from pac.core import scenario

    sc = scenario.load(DC_MOTOR)
    S, thetas = 3, {h.id: sc.model.theta(h.theta) for h in sc.hypotheses}
    ch = LoopChannels(V, model=sc.model)
    outs = feed(ch, model_loop(S, 2, {"J": 0.01, "b": 0.1}, thetas))
    for o in outs:
        validate(o)
        foxglove_decodes(o.spec.schema)
    assert [(d["k"], d["deg"]) for d in on(outs, "/pac/angle/truth")] == [
        (k, 0.5 * k) for k in range(S)]
    assert [(d["k"], d["deg"]) for d in on(outs, "/pac/angle/estimate")] == [
        (k, 0.5 * k + 0.25) for k in range(S)]
    assert [d["deg"] for d in on(outs, "/pac/angle/command")] == [10.0] * S
    assert [d["deg"] for d in on(outs, "/pac/angle/measured")] == [0.5 * k for k in range(S)]
    assert [d["x"] for d in on(outs, "/pac/state/truth")] == [
        {"angle": 0.5 * k, "rate": 0.5 * k + 1} for k in range(S)]
    assert [d["x"] for d in on(outs, "/pac/state/estimate")] == [
        {"angle": 0.5 * k + 0.25, "rate": 0.5 * k + 1.25} for k in range(S)]
    assert [d["theta"] for d in on(outs, "/pac/theta/truth")] == [{"J": 0.01, "b": 0.1}] * S
    assert not [o for o in outs if o.spec.topic.startswith("/pac/heading/")]
    specs = {o.spec.topic: o.spec for o in outs}
    x = specs["/pac/state/truth"].schema["properties"]["x"]["properties"]
    assert x == {"angle": {"type": "number", "description": "[deg]"},
                 "rate": {"type": "number", "description": "[deg/s]"}}
    assert specs["/pac/angle/truth"].schema["description"].endswith("[deg]")
    truth = specs[TRUTH].schema["properties"]
    assert truth["x"]["description"] == "x by state: angle [deg], rate [deg/s]"
    assert {p: v["description"] for p, v in truth["theta"]["properties"].items()} == {
        "J": "[kg m^2]", "b": "[N m s]"}
    report = specs[wire.worker_report_key(V, "h1")].schema["properties"]
    assert set(report["theta"]["properties"]) == {"J", "b"}


def test_the_dc_motors_bank_channels_name_its_parameters() -> None:
    """A moving bank of the DC motor (θ = (J, b)) after its move of tick 2, m1 in slot 0:
    /pac/bank/slots holds an array per parameter (J, b) for the bank in force at tick 3 and
    /pac/bank/move added_J, added_b, retired_J, retired_b; each validates against its schema
    (reference: the Bank and the control fed)."""
    from messages import DC_MOTOR

    from pac.core import scenario

    sc = scenario.load(DC_MOTOR)
    slots = tuple(wire.BankSlot(id=h.id, theta=sc.model.theta(h.theta)) for h in sc.hypotheses)
    added = wire.BankSlot(id="m1", theta={"J": 0.072, "b": 0.1})
    moved = (added, *slots[1:])
    bank = wire.Bank(run=RUN, epoch=1, k=3, fid="a", slots=moved, leader=-1, streak=0, added=1,
                     move=wire.BankMove(k=2, kind="extend", index=0, added=added,
                                        retired=slots[0]))
    control = wire.FusionControl(run=RUN, epoch=1, k=3, fid="a", u=0.0,
                                 posterior={s.id: 1 / len(moved) for s in moved}, x=(0.0, 0.0),
                                 alive=tuple(s.id for s in moved), missing=(), fallback=False,
                                 rejected=0)
    ch = LoopChannels(V, model=sc.model)
    outs = feed(ch, iter([(wire.fusion_bank_key(V, "a"), bank.encode()),
                          (wire.fusion_control_key(V, "a"), control.encode())]))
    (d,) = on(outs, "/pac/bank/slots")
    assert d["id"] == [s.id for s in moved] and "C" not in d
    assert d["J"] == [s.theta["J"] for s in moved] and d["b"] == [0.1] * len(moved)
    assert on(outs, "/pac/bank/move") == [{
        "run": RUN, "k": 2, "kind": "extend", "index": 0, "added": "m1", "added_J": 0.072,
        "added_b": 0.1, "retired": slots[0].id, "retired_J": slots[0].theta["J"],
        "retired_b": 0.1}]


def test_a_five_state_models_channels_follow_its_reference_and_measurement() -> None:
    """Reference: messages.FIVE_STATES (reference x2, index 2, in m; y = x1 − x2, no single
    state) and messages.model_loop; a truth of another size names no state."""
    from messages import FIVE_STATES, model_loop

    S = 2
    ch = LoopChannels(V, model=FIVE_STATES)
    outs = feed(ch, model_loop(S, 5, {"m1": 2.0, "k": 4.0}, {"h1": {"m1": 1.0, "k": 4.0},
                                                            "h2": {"m1": 2.0, "k": 4.0}}))
    for o in outs:
        validate(o)
        foxglove_decodes(o.spec.schema)
    assert [d["m"] for d in on(outs, "/pac/x2/truth")] == [0.5 * k + 2 for k in range(S)]
    assert [d["m"] for d in on(outs, "/pac/x2/estimate")] == [0.5 * k + 2.25 for k in range(S)]
    assert [d["m"] for d in on(outs, "/pac/x2/command")] == [10.0] * S
    assert [d["value"] for d in on(outs, "/pac/y/measured")] == [0.5 * k for k in range(S)]
    assert list(on(outs, "/pac/state/truth")[0]["x"]) == ["x1", "v1", "x2", "v2", "force"]
    assert on(outs, "/pac/state/truth")[1]["x"]["force"] == 0.5 + 4
    assert on(outs, "/pac/theta/truth")[0]["theta"] == {"m1": 2.0, "k": 4.0}
    three = wire.Truth(run=RUN, epoch=1, k=S, t=0.1 * S, x=(0.0, 0.0, 0.0),
                       theta={"J": 1.0, "C": 1.0}).encode()
    assert [o.spec.topic for o in ch.on_sample(2 * 10**18, TRUTH, three)] == [TRUTH]


@pytest.mark.parametrize(("unit", "name"), [("deg", "deg"), ("m", "m"), ("deg/s", "value"),
                                            ("kg m^2", "value"), ("", "value"), ("t", "value")])
def test_a_units_field_is_the_unit_when_it_can_be_a_field(unit: str, name: str) -> None:
    assert foxglove.unit_field(unit) == name


def test_a_state_named_like_a_models_channel_gets_a_topic_of_its_own() -> None:
    """A reference state named ``state`` (or ``theta``) would take the topic of every state's
    channel: it is ``/pac/x_state/...``, and no two channels share a topic or a schema name."""
    from messages import FIVE_STATES

    fam = replace(FIVE_STATES, states=("x1", "v1", "state", "v2", "force"), reference="state",
                  measurement=((0.0, 0.0, 1.0, 0.0, 0.0),))
    specs = foxglove.model_channels(fam).specs
    assert [s.topic for s in specs[:4]] == [
        "/pac/x_state/truth", "/pac/x_state/estimate", "/pac/x_state/command",
        "/pac/x_state/measured"]
    every = [*specs, *ALL_SPECS[len(specs):]]
    assert len({s.topic for s in every}) == len({s.schema_name for s in every}) == len(every)


def test_another_models_control_channels_carry_its_unit(tmp_path: Path) -> None:
    """REMUS's control is the stern-plane angle δs in rad (pac.core.vehicles.remus_pitch):
    /pac/u, /pac/u/applied and /pac/u_i/<wid> hold u in a field ``rad`` and their schemas
    say [rad], live and in a recording read back (reference: messages.model_loop, u = u_of(k)
    of replica a, u_i = 0.1 k, u_applied of measurement k the u of k − 1); the paper's stay
    ``V``."""
    from mcap.reader import make_reader
    from messages import model_loop, u_of

    from pac.core import scenario
    from pac.observe import recording

    sc = scenario.load("remus-depth")
    assert sc.model.control_unit == "rad"
    assert foxglove.model_channels().control_field == "V"
    S, thetas = 3, {h.id: sc.model.theta(h.theta) for h in sc.hypotheses}
    truth = sc.model.theta(sc.truth[0].theta)
    outs = feed(LoopChannels(V, model=sc.model), model_loop(S, 3, truth, thetas))
    wid = sc.hypothesis_ids[0]
    want = {"/pac/u": [(k, u_of(k)) for k in range(S)],
            "/pac/u/applied": [(k, u_of(k)) for k in range(S - 1)],
            f"/pac/u_i/{wid}": [(k, 0.1 * k) for k in range(S)]}
    for topic, series in want.items():
        assert [(d["k"], d["rad"]) for d in on(outs, topic)] == series, topic
    specs = {o.spec.topic: o.spec for o in outs}
    for topic in want:
        assert set(specs[topic].schema["properties"]) & {"V", "rad"} == {"rad"}
        assert specs[topic].schema["description"].endswith("[rad]")

    path = tmp_path / "remus.mcap"
    with recording.RecordingWriter(path, vehicle=V, model=sc.model) as w:
        for i, (key, payload) in enumerate(model_loop(S, 3, truth, thetas)):
            w.add_sample(10**18 + i, key, payload)
    with path.open("rb") as f:
        reader = make_reader(f)
        got: dict[str, list[tuple[int, float]]] = {}
        schemas: dict[str, str] = {}
        for schema, channel, message in reader.iter_messages(topics=list(want)):
            data = json.loads(message.data)
            got.setdefault(channel.topic, []).append((data["k"], data["rad"]))
            schemas[channel.topic] = json.loads(schema.data)["description"]
    assert got == want
    assert all(d.endswith("[rad]") for d in schemas.values()) and set(schemas) == set(want)
