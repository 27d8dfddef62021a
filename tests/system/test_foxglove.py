"""Foxglove on real runs (docs/foxglove.md): recordings every channel of which carries a schema
Foxglove decodes, and the live WebSocket server.

* Two real lockstep `pac run`s (plant, four workers, one fusion replica as processes, real
  zenoh on free loopback ports) recorded by one `pac record` process connected to both
  endpoints: an independent MCAP reader (the ``mcap`` package) finds a JSON Schema on every
  channel, and every message decodes with ``json`` and validates against its channel's schema
  (the ``jsonschema`` package); the recorder warns of the second run, naming it; `pac figures`
  refuses the file without --run, naming both runs, and with --run draws that run (reference:
  each run's own runs.npz).
* `pac foxglove` during a real lockstep `pac run`: a client speaking the Foxglove WebSocket
  protocol (the ``websockets`` package; docs: foxglove/ws-protocol docs/spec.md) receives the
  advertisement, subscribes to /pac/posterior and decodes binary messageData frames whose
  posteriors sum to 1 and are the run's own posterior rows, in tick order.

Every wait is bounded; every process started is ended by its pid.
"""

from __future__ import annotations

import json
import math
import signal
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from conftest import PAC_SCRIPT
from foxglove_subset import foxglove_decodes
from mcap.reader import make_reader
from procs import Procs  # tests/procs.py
from websockets.sync.client import connect

from pac import wire
from pac.bus import free_tcp_port
from pac.cli.figures import load_source
from pac.cli.main import main
from pac.observe import recording

pytestmark = pytest.mark.slow

V = wire.DEFAULT_VEHICLE
WIDS = ("j1", "j2", "j3", "j4")
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # newer SDKs speak the first
DERIVED = {"/pac/posterior", "/pac/heading/truth", "/pac/heading/estimate",
           "/pac/heading/command", "/pac/heading/measured", "/pac/u", "/pac/u/applied",
           "/pac/fusion", "/pac/missed", "/pac/latency", "/pac/alive",
           *(f"/pac/u_i/{w}" for w in WIDS)}




def run_argv(endpoint: str, out: Path, duration: float) -> list[str]:
    """A short lockstep `pac run` of sim1: one fusion replica, no spare (light on 2 cores)."""
    return [str(PAC_SCRIPT), "run", "sim1", "--lockstep", "--duration", str(duration),
            "--endpoint", endpoint, "--out", str(out), "--fusion", "1", "--spares", "0"]


def finish(procs: Procs, name: str, timeout: float = 300) -> None:
    assert procs.procs[name].wait(timeout=timeout) == 0, procs.text(name)[-3000:]


def run_id(out: Path) -> str:
    rid: str = json.loads((out / "summary.json").read_text())["loop"]["run_id"]
    return rid


@dataclass(frozen=True)
class TwoRuns:
    mcap: Path
    outs: tuple[Path, Path]
    runs: tuple[str, str]
    record_err: str


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwoRuns]:
    tmp = tmp_path_factory.mktemp("two_runs")
    procs = Procs(tmp)
    try:
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        mcap = tmp / "loop.mcap"
        # started before the loop, the recorder (a client of the run's hub) waits for the
        # hub, attaches to the first run's and, once it has gone, to the second's
        rec = procs.start("record", [str(PAC_SCRIPT), "record", "--out", str(mcap),
                                     "--scenario", "sim1", "--connect", endpoint])
        procs.wait_for("record", r"waiting for the loop's hub", timeout=60)
        outs = (tmp / "run1", tmp / "run2")
        for i, (out, duration) in enumerate(zip(outs, (2.0, 3.0), strict=True)):
            procs.start(f"run{i + 1}", run_argv(endpoint, out, duration))
            finish(procs, f"run{i + 1}")
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=60) == 0, procs.text("record")
        yield TwoRuns(mcap, outs, (run_id(outs[0]), run_id(outs[1])), procs.text("record"))
    finally:
        procs.stop_all()


def test_every_channel_has_a_schema_and_every_message_validates(two_runs: TwoRuns) -> None:
    validators: dict[int, Any] = {}
    counts: dict[str, int] = {}
    with two_runs.mcap.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for channel in summary.channels.values():
            assert channel.schema_id != 0, channel.topic
            assert channel.message_encoding == "json", channel.topic
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema", channel.topic
            doc = json.loads(schema.data)
            foxglove_decodes(doc)
            validators[channel.schema_id] = jsonschema.Draft202012Validator(doc)
        for schema, channel, message in reader.iter_messages():
            validators[schema.id].validate(json.loads(message.data))
            assert message.log_time == message.publish_time > 1.6e18  # ns since the epoch
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert sum(counts.values()) == summary.statistics.message_count
    topics = set(counts)
    assert DERIVED <= topics, DERIVED - topics
    assert {wire.measurement_key(V), wire.truth_key(V), wire.fusion_control_key(V, "a"),
            *(wire.worker_report_key(V, w) for w in WIDS)} <= topics
    assert any("/alive/" in t for t in topics)
    # two runs of 20 and 30 ticks, one control per tick
    assert counts["/pac/posterior"] <= 50 and counts[wire.measurement_key(V)] <= 50


def test_record_warns_of_the_second_run_naming_it(two_runs: TwoRuns) -> None:
    first, second = two_runs.runs
    warnings = [line for line in two_runs.record_err.splitlines() if " WARNING " in line]
    assert len(warnings) == 1, two_runs.record_err
    assert repr(second) in warnings[0] and repr(first) in warnings[0]
    assert recording.recording_metadata(two_runs.mcap)["runs"] == f"{first},{second}"


def test_figures_refuses_several_runs_and_draws_the_one_asked(
        two_runs: TwoRuns, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["figures", str(two_runs.mcap), "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert all(r in err for r in two_runs.runs) and "--run" in err, err
    assert not (tmp_path / "none").exists()
    for run, out, steps in zip(two_runs.runs, two_runs.outs, (20, 30), strict=True):
        png = tmp_path / run
        assert main(["figures", str(two_runs.mcap), "--run", run, "--out", str(png)]) == 0
        printed = capsys.readouterr().out.split()
        assert len(printed) == 5 and all(Path(p).stat().st_size > 10_000 for p in printed)
        arrays, summary = load_source(two_runs.mcap, run)
        assert summary["run"] == run and summary["steps"] <= steps
        k0, S = summary["first_tick"], summary["steps"]
        with np.load(out / "runs.npz") as ref:  # the run's own record, on the recorded ticks
            for key in ("z", "u", "posterior"):
                np.testing.assert_allclose(arrays[key][0], ref[key][0, k0:k0 + S], rtol=0,
                                           atol=1e-12, err_msg=key)


def frames(ws: Any, deadline: float) -> Iterator[str | bytes]:
    """The server's messages until ``deadline`` (monotonic)."""
    while (left := deadline - time.monotonic()) > 0:
        try:
            yield ws.recv(timeout=left)
        except TimeoutError:
            return


def test_live_posterior_over_the_foxglove_websocket(tmp_path: Path) -> None:
    procs = Procs(tmp_path)
    try:
        endpoint, port = f"tcp/127.0.0.1:{free_tcp_port()}", free_tcp_port()
        fox = procs.start("foxglove", [str(PAC_SCRIPT), "foxglove", "--connect", endpoint,
                                       "--port", str(port)])
        procs.wait_for("foxglove", rf"on ws://127\.0\.0\.1:{port}", timeout=60, stream="out")
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                     open_timeout=30) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info = json.loads(ws.recv(timeout=30))
            assert info["op"] == "serverInfo"
            out = tmp_path / "run"
            procs.start("run", run_argv(endpoint, out, 10.0))
            channels: dict[str, dict[str, Any]] = {}
            received: list[tuple[int, dict[str, float]]] = []
            # subscription id -> channel id. The server may answer a subscription sent right
            # after the channel's advertise with "Unknown channel ID" (the SDK sends the advertise
            # before it registers the channel for the client): the client subscribes again.
            subscribed: dict[int, int] = {}

            def subscribe(channel_id: int) -> None:
                sub_id = 7 + len(subscribed)
                subscribed[sub_id] = channel_id
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": sub_id, "channelId": channel_id}]}))

            for frame in frames(ws, deadline=time.monotonic() + 240):
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                        posterior = channels.get("/pac/posterior")
                        if posterior is not None and posterior["id"] not in subscribed.values():
                            subscribe(posterior["id"])
                    elif (msg["op"] == "status" and len(subscribed) < 5
                          and "unknown channel" in msg.get("message", "").lower()):
                        subscribe(channels["/pac/posterior"]["id"])
                    continue
                # messageData: opcode 0x01, uint32 subscription id, uint64 time [ns], payload
                opcode, sub, t_ns = struct.unpack_from("<BIQ", frame)
                assert opcode == 1 and sub in subscribed, (opcode, sub, subscribed)
                received.append((t_ns, json.loads(frame[13:])))
                if len(received) >= 20:
                    break
        finish(procs, "run")
        fox.send_signal(signal.SIGINT)
        assert fox.wait(timeout=60) == 0, procs.text("foxglove")
        assert "stopped serving" in procs.text("foxglove")
    finally:
        procs.stop_all()

    for topic in ("/pac/posterior", wire.measurement_key(V), "/pac/heading/truth"):
        c = channels[topic]
        assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema"), c
        foxglove_decodes(json.loads(c["schema"]))
    assert len(received) >= 5, received
    times = [t for t, _ in received]
    assert times == sorted(times) and times[0] > 1.6e18
    summary = json.loads((out / "summary.json").read_text())
    ids = [h["id"] for h in summary["hypotheses"]]
    with np.load(out / "runs.npz") as ref:
        rows = ref["posterior"][0]
    tick = -1
    for _, p in received:  # each the posterior of a tick after the previous one's
        assert math.fsum(p.values()) == pytest.approx(1.0, abs=1e-9)
        vec = np.array([p[i] for i in ids])
        later = np.flatnonzero(np.all(np.abs(rows[tick + 1:] - vec) <= 1e-12, axis=1))
        assert later.size >= 1, (tick, p)
        tick += 1 + int(later[0])
