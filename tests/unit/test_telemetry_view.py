"""Telemetry on the in-memory bus: the LoopView state, the Observer, `pac monitor`'s view and
line, and `pac record`'s recordings (docs/architecture.md §7).

Tests feed a :class:`LoopView` synthetic messages (built with :mod:`pac.wire`, so they are
what the services publish), including garbage that must be counted as rejected, and run the
Observer, the monitor and the Recorder on the in-memory bus; recordings are written to and
read from files. The real-process tests of the same parts are tests/system/test_telemetry.py.
"""

from __future__ import annotations

import base64
import io
import json
import math
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgpack
import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader
from messages import (
    CTRL_A,
    DC_MOTOR,
    MEAS,
    MOVE,
    MOVED,
    RUN,
    SLOTS,
    THETA,
    TRUTH,
    WIDS,
    V,
    bank,
    batched,
    control,
    loop,
    measurement,
    moving_loop,
    posterior_at,
    report,
    truth,
    u_of,
)
from rich.console import Console

from pac import wire
from pac.bus import MemoryNetwork
from pac.cli import monitor
from pac.core import scenario
from pac.observe import foxglove, recording, telemetry
from pac.observe.telemetry import LoopView, Observer

# ---------------------------------------------------------------------------------------------
# synthetic messages: tests/messages.py


def feed(view: LoopView, samples: Iterator[tuple[str, bytes]] | list[tuple[str, bytes]],
         t0: float = 100.0, dt: float = 0.02) -> None:
    for i, (key, payload) in enumerate(samples):
        view.on_sample(key, payload, now=t0 + dt * i)


# ---------------------------------------------------------------------------------------------
# LoopView


def test_view_follows_an_ideal_loop() -> None:
    view = LoopView(V)
    feed(view, loop(10))
    assert view.run == RUN
    assert view.tick == 9
    assert view.t == pytest.approx(0.9, abs=1e-12)
    assert view.z == 4.5 and view.psi_cmd == 10.0
    assert view.heading == pytest.approx(4.51, abs=1e-12)  # truth x1 of tick 9
    assert view.J_true == 2560.0
    # u(9) comes from the first control of tick 9 (no measurement 10 yet)
    assert (view.u, view.u_tick) == (u_of(9), 9)
    assert [h.wid for h in view.hypothesis_order()] == list(WIDS)  # by J
    for h in view.hypothesis_order():
        assert h.J == THETA[h.wid]
        assert h.posterior == pytest.approx(posterior_at(9)[h.wid], abs=1e-12)
        assert h.report_k == 9
    rep = view.replicas["a"]
    assert (rep.k, rep.u, rep.fallback, rep.missing, rep.controls) == (9, u_of(9), False, (), 10)
    # ticks 0..8 judged applied at the next measurement; tick 9 has none yet
    assert view.missed_ticks == 0
    assert view.judged_ticks == 9
    assert view.rejected_total == 0
    # history: one row per tick with the true heading and the applied control
    rows = list(view.history)
    assert [r.k for r in rows] == list(range(10))
    assert rows[3].heading == pytest.approx(1.51, abs=1e-12)
    assert rows[3].u == u_of(3)


def test_forged_bank_slots_cost_the_view_bounded_memory() -> None:
    """100 forged Banks of 256 new slot ids each (an outsider's flood on a replica's bank key)
    leave at most telemetry.HYPOTHESES_KEPT hypotheses, the newest bank's among them."""
    view = LoopView(V)
    feed(view, moving_loop(4))
    for n in range(100):
        slots = tuple(wire.BankSlot(id=f"x{n}_{i}", theta={"J": 1.0 + i, "C": 150.0})
                      for i in range(256))
        view.on_sample(*bank(10 + n, slots), now=200.0 + n)
    assert len(view.hypotheses) <= telemetry.HYPOTHESES_KEPT
    assert {s.id for s in slots} <= set(view.hypotheses)
    assert view.bank_ids() == [s.id for s in slots]


def test_view_u_is_replaced_by_the_plants_u_applied() -> None:
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (CTRL_A, control(0, 0.5))])
    assert (view.u, view.u_tick) == (0.5, 0)
    view.on_sample(MEAS, measurement(1, 0.4), now=1.0)  # the plant says it applied 0.4
    assert (view.u, view.u_tick) == (0.4, 0)


def test_missed_tick_is_counted_once_after_one_tick_of_grace() -> None:
    view = LoopView(V)
    samples = list(loop(8, skip_control=frozenset({3})))
    # up to and including measurement 4 (which reports the held u(2)): not judged yet
    upto4 = samples.index((MEAS, measurement(4, u_of(2))))
    feed(view, samples[: upto4 + 1])
    assert view.missed_ticks == 0
    feed(view, samples[upto4 + 1:])
    assert view.missed_ticks == 1
    assert view.judged_ticks == 7  # ticks 0..6


def test_control_arriving_after_the_next_measurement_is_not_a_miss() -> None:
    """Samples of different publishers may arrive out of order: a control for tick k seen
    after measurement k+1 (which reports exactly that u) was applied."""
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (MEAS, measurement(1, u_of(0))),
                (CTRL_A, control(0, u_of(0))), (CTRL_A, control(1, u_of(1))),
                (MEAS, measurement(2, u_of(1))), (MEAS, measurement(3, u_of(1)))])
    assert view.missed_ticks == 0
    assert view.judged_ticks == 2


def test_a_control_proving_its_tick_applied_retracts_a_miss_verdict() -> None:
    """Lockstep on a busy machine: control 0 reaches the observer after measurement 2 (a tick
    is a few ms, less than one link's delay); measurement 1 reports its u, so the plant
    applied it — the miss verdict is retracted, and the verdicts say so in order."""
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (MEAS, measurement(1, u_of(0))),
                (CTRL_A, control(1, u_of(1))), (MEAS, measurement(2, u_of(1)))])
    assert view.missed_ticks == 1 and (0, True) in view.verdicts
    feed(view, [(CTRL_A, control(0, u_of(0)))])
    assert view.missed_ticks == 0 and list(view.verdicts)[-1] == (0, False)
    feed(view, [(CTRL_A, control(0, u_of(0)))])  # a copy changes nothing
    assert view.missed_ticks == 0 and view.judged_ticks == 2


def test_late_control_that_the_plant_did_not_apply_is_a_miss() -> None:
    """Real time: control 1 came after the plant's deadline; the plant held u(0)."""
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (CTRL_A, control(0, u_of(0))),
                (MEAS, measurement(1, u_of(0))), (MEAS, measurement(2, u_of(0))),
                (CTRL_A, control(1, u_of(1))), (MEAS, measurement(3, u_of(0)))])
    assert view.missed_ticks == 1


def test_view_counts_a_late_unapplied_control_as_missed() -> None:
    view = LoopView(V)
    feed(view, loop(6, late_control=frozenset({2})))
    assert view.missed_ticks == 1 and view.judged_ticks == 5


def test_standby_replica_control_counts_as_applied() -> None:
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)), (CTRL_A, control(0, u_of(0))),
                (wire.fusion_control_key(V, "b"), control(0, u_of(0), fid="b")),
                (MEAS, measurement(1, u_of(0))),
                (wire.fusion_control_key(V, "b"), control(1, u_of(1), fid="b")),
                (MEAS, measurement(2, u_of(1))), (MEAS, measurement(3, u_of(1)))])
    assert view.missed_ticks == 0
    assert sorted(view.replicas) == ["a", "b"]
    assert view.replicas["a"].k == 0 and view.replicas["b"].k == 1


def test_attaching_mid_run_counts_no_spurious_miss() -> None:
    view = LoopView(V)
    samples = list(loop(12))
    start = samples.index((MEAS, measurement(6, u_of(5))))
    # attached just after control 5 went by: tick 5 was never observed, so never judged
    feed(view, samples[start:])
    assert view.tick == 11
    assert view.missed_ticks == 0
    assert view.judged_ticks == 5  # ticks 6..10


def test_fallback_and_missing_worker_shown() -> None:
    view = LoopView(V)
    feed(view, [(MEAS, measurement(0, 0.0)),
                (CTRL_A, control(0, 0.0, fallback=True, missing=("j3",)))])
    rep = view.replicas["a"]
    assert rep.fallback and rep.missing == ("j3",) and rep.fallbacks == 1
    assert view.hypotheses["j3"].posterior is None
    assert sum(h.posterior or 0.0 for h in view.hypotheses.values()) == pytest.approx(1.0)


GARBAGE = [
    (wire.worker_report_key(V, "j1"), b"\xc1not msgpack", "worker_report", "msgpack"),
    (MEAS, msgpack.packb({"v": 5, "run": RUN, "epoch": 1, "k": "seven"}), "measurement", "missing"),
    (MEAS, msgpack.packb({"v": 5, "run": RUN, "epoch": 1,
        "k": 3, "t": 0.3, "z": "x", "u_applied": 0.0,
                          "psi_cmd": 0.0}), "measurement", "type"),
    (MEAS, msgpack.packb({"v": 5, "run": RUN, "epoch": 1, "k": 3, "t": 0.3, "z": math.nan,
                          "u_applied": 0.0, "psi_cmd": 0.0}), "measurement", "nonfinite"),
    (MEAS, msgpack.packb({"v": wire.PROTOCOL_VERSION + 1, "run": RUN}), "measurement", "version"),
    (MEAS, msgpack.packb([1, 2, 3]), "measurement", "not_map"),
    (TRUTH, b"", "truth", "msgpack"),
    # a report of j2 on j1's key
    (wire.worker_report_key(V, "j1"), report(0, "j2"), "worker_report", "mismatch"),
    (CTRL_A, control(0, 0.1, fid="b"), "fusion_control", "mismatch"),
    (CTRL_A, b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1), "fusion_control", "size"),
    (wire.heading_cmd_key(V), msgpack.packb({"v": 5, "psi_cmd": math.inf}), "heading_cmd",
     "nonfinite"),
    (f"pac/{V}/plant/bogus", b"anything", "key", "key"),
    (f"pac/{V}/alive/worker/j1", b"a put on a token key", "alive", "key"),
]


def test_garbage_is_counted_by_kind_of_key_and_never_raises() -> None:
    view = LoopView(V)
    feed(view, loop(3))
    before = view.snapshot(now=200.0)
    for key, payload, _, _ in GARBAGE:
        view.on_sample(key, payload, now=200.0)
    expected: dict[str, int] = {}
    for _, _, kind, _ in GARBAGE:
        expected[kind] = expected.get(kind, 0) + 1
    assert view.rejected_by_kind() == expected
    assert view.rejected_total == len(GARBAGE)
    for _, _, kind, reason in GARBAGE:
        assert view.rejected[kind].count(wire.RejectReason(reason)) >= 1, (kind, reason)
    after = view.snapshot(now=200.0)
    for field in ("tick", "u", "heading", "posterior", "fusion", "missed_ticks"):
        assert after[field] == before[field], field


def test_other_vehicles_are_ignored_not_rejected() -> None:
    view = LoopView(V)
    view.on_sample(wire.measurement_key("auv1"), b"junk", now=0.0)
    assert view.rejected_total == 0 and view.ignored == 1 and view.tick is None


def test_fixed_run_rejects_other_runs() -> None:
    view = LoopView(V, run=RUN)
    feed(view, [(MEAS, measurement(0, 0.0, run="other")), (CTRL_A, control(0, 0.1, run="x"))])
    assert view.tick is None
    assert view.rejected["measurement"].count(wire.RejectReason.RUN) == 1
    assert view.rejected["fusion_control"].count(wire.RejectReason.RUN) == 1


def test_following_mode_resets_on_a_new_run() -> None:
    view = LoopView(V)
    feed(view, loop(6, skip_control=frozenset({2})))
    assert view.missed_ticks == 1
    view.on_sample(CTRL_A, control(7, 0.3), now=300.0)  # a straggler of r1: shown
    feed(view, loop(2, run="r2"), t0=400.0)
    assert view.run == "r2" and view.tick == 1 and view.missed_ticks == 0
    view.on_sample(CTRL_A, control(9, 0.3, run=RUN), now=401.0)  # r1 again: ignored
    assert view.replicas["a"].k == 1 and view.ignored == 1


def test_liveliness_tokens() -> None:
    view = LoopView(V)
    for key in (wire.alive_key(V, "plant", "plant"), wire.alive_key(V, "worker", "j2"),
                wire.alive_key(V, "fusion", "a"), wire.alive_key(V, "fusion", "b")):
        view.on_liveliness(key, True)
    view.on_liveliness(wire.alive_key(V, "fusion", "b"), False)
    view.on_liveliness("not/a/key", True)
    view.on_liveliness(wire.alive_key("auv1", "worker", "j9"), True)
    assert view.is_alive("plant", "plant")
    assert view.alive_ids("worker") == ["j2"] and "j2" in view.hypotheses
    assert view.alive_ids("fusion") == ["a"]
    assert "j9" not in view.hypotheses


def test_ticks_per_second_over_a_sliding_window() -> None:
    view = LoopView(V)
    for k in range(40):  # 20 ticks/s
        view.on_sample(MEAS, measurement(k, 0.0), now=10.0 + 0.05 * k)
    assert view.ticks_per_s(now=10.0 + 0.05 * 39) == pytest.approx(20.0, rel=1e-9)
    assert view.ticks_per_s(now=100.0) == 0.0  # stopped


def test_heading_command_from_an_operator() -> None:
    view = LoopView(V)
    view.on_sample(wire.heading_cmd_key(V), wire.HeadingCommand(psi_cmd=-15.0).encode(), 0.0)
    assert view.operator_psi_cmd == -15.0


# ---------------------------------------------------------------------------------------------
# Observer (in-memory bus)


def test_observer_callbacks_only_enqueue_and_pump_applies() -> None:
    net = MemoryNetwork()
    with net.bus() as plant_bus, net.bus() as obs_bus:
        obs = Observer(obs_bus, V).start()
        try:
            token = plant_bus.declare_token(wire.alive_key(V, "plant", "plant"))
            for key, payload in loop(5):
                plant_bus.publish(key, payload)
            plant_bus.publish(wire.worker_report_key(V, "j1"), b"garbage")
            assert obs.view.tick is None  # nothing applied before pump
            n = obs.pump(timeout=1.0)
            assert n == 1 + 5 * 7 + 1
            assert obs.view.tick == 4 and obs.view.is_alive("plant", "plant")
            assert obs.view.rejected_by_kind() == {"worker_report": 1}
            token.close()
            assert obs.pump(timeout=1.0) == 1
            assert not obs.view.is_alive("plant", "plant")
            assert obs.pump(timeout=0.0) == 0
        finally:
            obs.close()
        plant_bus.publish(MEAS, measurement(9, 0.0))
        assert obs.pump(timeout=0.0) == 0  # undeclared


# ---------------------------------------------------------------------------------------------
# rendering


def test_sparkline_and_bar() -> None:
    assert monitor.sparkline([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]) == "▁▂▃▄▅▆▇█"
    assert monitor.sparkline([1.0, math.nan, 1.0]) == "▅ ▅"
    assert monitor.sparkline([5.0, 0.0], lo=0.0, hi=10.0) == "▅▁"
    assert monitor.bar(1.0, 4) == "████"
    assert monitor.bar(0.5, 4) == "██  "
    assert monitor.bar(1 / 16, 2) == "▏ "
    assert monitor.bar(math.nan, 3) == "   "


def test_render_and_plain_line_show_the_loop() -> None:
    view = LoopView(V)
    view.on_liveliness(wire.alive_key(V, "plant", "plant"), True)
    for w in WIDS:
        view.on_liveliness(wire.alive_key(V, "worker", w), True)
    view.on_liveliness(wire.alive_key(V, "fusion", "a"), True)
    feed(view, loop(8, skip_control=frozenset({4})))
    view.on_sample(TRUTH, b"\xc1", now=1000.0)
    console = Console(width=120, record=True, color_system=None, file=io.StringIO())
    console.print(monitor.render(view, now=100.2))
    text = console.export_text()
    for needle in ("tick 7", "run r1", "2560", "10240", "j1", "j4", "missed ticks 1",
                   "rejected payloads 1 (truth 1)", "workers 4/4", "plant ● up"):
        assert needle in text, needle
    line = monitor.format_line(view, now=100.2)
    assert line.startswith("k=7 t=0.70 ")
    assert "workers=4/4" in line and "fusion=a" in line and "missed=1" in line
    assert f"j1:{posterior_at(7)['j1']:.3f}" in line
    assert "rejected=1" in line


def test_the_monitor_shows_lies_quarantine_and_conflicts() -> None:
    """Fusion's per-worker implausible counts and quarantined workers (docs/protocol.md §8.1)
    and two different controls for one tick from one replica (a conflict)."""
    view = LoopView(V)
    feed(view, loop(3))
    liar = wire.FusionControl(run=RUN, epoch=1, k=3, fid="a", u=0.5, posterior={"j2": 1.0},
                              x=(0.0, 0.0, 0.0), alive=("j2",), missing=("j1", "j3", "j4"),
                              fallback=False, rejected=0, implausible={"j1": 7},
                              quarantined=("j1",))
    view.on_sample(MEAS, measurement(3, u_of(2)), now=101.0)
    view.on_sample(CTRL_A, liar.encode(), now=101.0)
    assert view.replicas["a"].quarantined == ("j1",) and view.conflicts == 0
    view.on_sample(CTRL_A, msgspec.structs.replace(liar, u=9.0).encode(),
                   now=101.0)  # same tick, same replica, another u
    assert view.conflicts == 1
    console = Console(width=160, record=True, color_system=None, file=io.StringIO())
    console.print(monitor.render(view, now=101.0))
    text = console.export_text()
    assert "j1:7" in text and "conflicts 1" in text and "quarantined" in text
    line = monitor.format_line(view, now=101.0)
    assert "implausible=j1:7" in line and "quarantined=j1" in line and "conflicts=1" in line


@pytest.mark.parametrize(("spec", "reference"), [(None, "heading"), (DC_MOTOR, "angle")],
                         ids=["paper", "dc-motor"])
def test_monitor_main_on_the_memory_bus_prints_a_final_line(spec: str | None, reference: str
                                                            ) -> None:
    """A publisher thread waits for the monitor's subscriber, publishes a loop and stops the
    monitor, whose last line (after draining its queue) shows the last tick, the reference
    state named as ``--scenario``'s model names it (the paper's heading by default)."""
    net = MemoryNetwork()
    out = io.StringIO()
    stop = threading.Event()
    with net.bus() as plant_bus:

        def publish() -> None:
            try:
                if plant_bus.wait_for_subscribers(MEAS, timeout=10.0):
                    for key, payload in loop(3):
                        plant_bus.publish(key, payload)
            finally:
                stop.set()

        publisher = threading.Thread(target=publish)
        publisher.start()
        try:
            cfg = monitor.MonitorConfig(plain=True, duration=30.0, scenario=spec)
            assert monitor.main(cfg, stop, bus_factory=lambda _: net.bus(), out=out) == 0
        finally:
            stop.set()
            publisher.join(timeout=10)
        assert not publisher.is_alive()
    lines = out.getvalue().splitlines()
    assert lines and lines[-1].startswith("k=2 t=0.20 "), lines
    assert "missed=0" in lines[-1] and f" {reference}=" in lines[-1]


def test_watch_live_view_on_a_terminal_console() -> None:
    """The rich live view (what a terminal gets), drawn into a forced-terminal console."""
    net = MemoryNetwork()
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=120, color_system=None)
    stop = threading.Event()
    with net.bus() as plant_bus, net.bus() as obs_bus, Observer(obs_bus, V) as obs:
        for key, payload in loop(4):
            plant_bus.publish(key, payload)
        stop.set()  # no loop iteration: only the last frame, which drains the queue
        monitor.watch(obs, stop, console=console)
        assert obs.view.tick == 3
        text = buf.getvalue()
        assert "pac monitor" in text and "tick 3" in text and "hypotheses" in text
        console.print(monitor.render(obs.view, title="pac demo"))  # as a demo would
        assert "pac demo" in buf.getvalue()


# ---------------------------------------------------------------------------------------------
# recording (files, in-memory bus)


def write_synthetic(path: Path, samples: list[tuple[str, bytes]]) -> list[tuple[int, str, bytes]]:
    rows = [(1_000_000_000 + 10_000_000 * i, key, payload)
            for i, (key, payload) in enumerate(samples)]
    with recording.RecordingWriter(path, vehicle=V) as w:
        w.add_liveliness(999_000_000, wire.alive_key(V, "worker", "j1"), True)
        for t_ns, key, payload in rows:
            w.add_sample(t_ns, key, payload)
    return rows


def test_recording_round_trip_is_valid_mcap(tmp_path: Path) -> None:
    """Every protocol message comes back as the JSON of the message received (its msgpack
    re-encoding is the payload sent), garbage on /pac/rejected with its bytes, a token event
    as {"alive": bool}; every channel is JSON under a JSON Schema."""
    samples = [*loop(4), (wire.worker_report_key(V, "j1"), b"\xc1garbage")]
    path = tmp_path / "r.mcap"
    rows = write_synthetic(path, samples)
    assert recording.is_recording(path) and not recording.is_recording(tmp_path / "nope")
    got = list(recording.read_recording(path))
    assert [(e.topic, foxglove.from_json(e.topic, e.data).encode()) for e in got] == \
        [(k, p) for _, k, p in rows[:-1]]
    assert [e.t for e in got] == pytest.approx([t / 1e9 for t, _, _ in rows[:-1]], abs=1e-9)
    [bad] = recording.read_recording(path, kinds=(foxglove.KIND_REJECTED,))
    assert bad.topic == foxglove.REJECTED_TOPIC and bad.t == pytest.approx(rows[-1][0] / 1e9)
    assert (bad.data["key"], bad.data["kind"], bad.data["reason"]) == (
        wire.worker_report_key(V, "j1"), "worker_report", "msgpack")
    assert base64.b64decode(bad.data["payload"]) == b"\xc1garbage"
    [token] = recording.read_recording(path, kinds=(foxglove.KIND_LIVELINESS,))
    assert (token.topic, token.data) == (wire.alive_key(V, "worker", "j1"), {"alive": True})
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert {k for k, _ in samples} | {wire.alive_key(V, "worker", "j1"), "/pac/posterior",
                                      foxglove.REJECTED_TOPIC} <= set(topics)
    assert all(c.message_encoding == "json" and c.schema_id != 0 for c in topics.values())
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    meta = recording.recording_metadata(path)
    assert meta["vehicle"] == V and meta["samples"] == str(len(samples))
    assert meta["runs"] == RUN and int(meta["messages"]) == summary.statistics.message_count


def test_not_a_recording_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world")
    with pytest.raises(recording.RecordingError, match="not an MCAP"):
        list(recording.read_recording(bad))
    with pytest.raises(FileNotFoundError):
        list(recording.read_recording(tmp_path / "missing.mcap"))


def test_a_format_1_recording_is_refused_with_the_reason(tmp_path: Path) -> None:
    """Format 1 (msgpack payloads on schema-less channels), written here as pac wrote it."""
    from mcap.writer import Writer

    path = tmp_path / "old.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="pac")
        cid = w.register_channel(topic=MEAS, message_encoding="msgpack", schema_id=0,
                                 metadata={"kind": "sample"})
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=measurement(0, 0.0))
        w.finish()
    with pytest.raises(recording.RecordingError, match="format 1"):
        recording.recording_to_arrays(path)


def test_recording_to_arrays_rebuilds_the_applied_trajectory(tmp_path: Path) -> None:
    S = 8
    samples = [*loop(S, skip_control=frozenset({5}), late_control=frozenset({2})),
               (CTRL_A, b"\xc1"), (f"pac/{V}/nope", b"")]
    path = tmp_path / "r.mcap"
    write_synthetic(path, samples)
    arrays, summary = recording.recording_to_arrays(path)
    # the reference is messages.loop: u(k) = u_of(k); the plant held u(1) over
    # tick 2 (its control came late, recorded but not applied) and u(4) over tick 5
    u_ref = np.array([u_of(k) for k in range(S)])
    u_ref[2], u_ref[5] = u_of(1), u_of(4)
    np.testing.assert_array_equal(arrays["u"][0], u_ref)
    np.testing.assert_array_equal(arrays["z"][0], 0.5 * np.arange(S))
    np.testing.assert_allclose(arrays["t"], 0.1 * np.arange(S), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(arrays["x_true"][0, :, 0], 0.5 * np.arange(S) + 0.01)
    assert arrays["posterior"].shape == (1, S, 4)
    for k in range(S):
        if k in (2, 5):  # as the plant records a missed tick: a gap (NaN), not zeros
            assert np.isnan(arrays["posterior"][0, k]).all() and arrays["missed"][k]
            assert np.isnan(arrays["x_hat"][0, k]).all() and not arrays["alive"][k].any()
            continue
        np.testing.assert_allclose(arrays["posterior"][0, k],
                                   [posterior_at(k)[w] for w in WIDS], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(arrays["x_hat"][0, k], [0.5 * k, 0.0, 0.0])
    assert arrays["alive"].shape == (S, 4) and arrays["alive"][~arrays["missed"]].all()
    assert not arrays["u_desired"].any() and not summary["u_desired_known"]
    assert summary["hypotheses"] == [{"id": w, "J": THETA[w], "C": 150.0} for w in WIDS]
    assert summary["mc"] == 1 and summary["steps"] == S and summary["run"] == RUN
    assert summary["missed_ticks"] == 2 and summary["missing_ticks"] == []
    # eq. (10) over the 6 ticks with a control: x1 − x̂1 = 0.01 on each (messages.truth)
    assert summary["ticks_without_control"] == 2
    assert summary["heading_estimate_mse_deg2"] == pytest.approx(1e-4, rel=1e-9)
    assert summary["rejected"] == {"fusion_control": {"msgpack": 1}, "key": {"key": 1}}
    assert len(summary["segments"]) == 1 and summary["segments"][0]["J_true"] == 2560.0
    assert summary["segments"][0]["true_id"] == "j1"


def test_a_loop_of_batched_reports_looks_the_same_to_the_monitor_and_a_recording(
        tmp_path: Path) -> None:
    """Reports that come as one batch a tick (docs/protocol.md §6.3.1): the monitor's view of
    every hypothesis and a recording's arrays are those of the same reports alone."""
    views = [LoopView(V), LoopView(V)]
    feed(views[0], loop(8))
    feed(views[1], batched(loop(8)))
    alone, together = ([(h.wid, h.posterior, h.report_k, h.J) for h in v.hypothesis_order()]
                       for v in views)
    assert together == alone and views[1].rejected_total == 0
    arrays = []
    for name, samples in (("alone", loop(8)), ("batched", batched(loop(8)))):
        write_synthetic(tmp_path / f"{name}.mcap", list(samples))
        arrays.append(recording.recording_to_arrays(tmp_path / f"{name}.mcap")[0])
    for key in ("u", "z", "posterior", "x_hat", "alive"):
        np.testing.assert_array_equal(arrays[1][key], arrays[0][key], err_msg=key)


def test_recording_to_arrays_with_an_actuator_limit(tmp_path: Path) -> None:
    """With the scenario's u_max the plant reports u_applied = clip(u); the control it applied
    is the one whose saturated u equals that (reference: the loop written here, u_max = 2 V).
    Without the limit those ticks would not match any control."""
    S, u_max = 6, 2.0
    u_cmd = [3.0, -1.5, -4.0, 2.0, 0.5, 7.0]  # fused, unsaturated, as fusion publishes it
    samples: list[tuple[str, bytes]] = []
    applied = 0.0
    for k in range(S):
        samples += [(MEAS, measurement(k, applied)), (TRUTH, truth(k)),
                    (CTRL_A, control(k, u_cmd[k]))]
        applied = min(max(u_cmd[k], -u_max), u_max)
    path = tmp_path / "r.mcap"
    write_synthetic(path, samples)
    sc = replace(scenario.load("sim1").with_duration(0.1 * S), u_max=u_max)
    arrays, summary = recording.recording_to_arrays(path, sc)
    np.testing.assert_array_equal(arrays["u"][0], [2.0, -1.5, -2.0, 2.0, 0.5, 2.0])
    assert not arrays["missed"].any() and summary["missed_ticks"] == 0
    np.testing.assert_allclose(arrays["posterior"][0, 2], [posterior_at(2)[w] for w in WIDS],
                               rtol=0, atol=1e-12)
    unlimited, _ = recording.recording_to_arrays(path, replace(sc, u_max=None))
    assert unlimited["missed"].tolist() == [True, False, True, False, False, False]


@pytest.mark.slow  # five PNGs: 1.9 s of CPU; in `make test`
def test_figures_from_a_recording_draw_missed_ticks_as_gaps(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`pac figures loop.mcap` with ticks without control: the figures are drawn, and their
    legends count the gaps (the gap itself: tests/unit/test_figures.py)."""
    from pac.cli.main import main

    path = tmp_path / "r.mcap"
    write_synthetic(path, list(loop(30, skip_control=frozenset({5, 6, 7}))))
    assert main(["figures", str(path), "--out", str(tmp_path / "png")]) == 0
    printed = capsys.readouterr().out.split()
    assert len(printed) == 5 and all(Path(p).stat().st_size > 10_000 for p in printed)


def test_a_moving_banks_recording(tmp_path: Path) -> None:
    """Reference: messages.moving_loop with the newcomer reporting. An independent reader (the
    mcap package, jsonschema)
    finds a JSON Schema on every channel, the Banks' included, and every message valid under
    it; recording_to_arrays gives posterior and alive per slot and the slots' θ per tick
    (bank_J, bank_C), as the plant's record does (plant/service.py TrajectoryRecorder),
    and the move."""
    import jsonschema

    S = 6
    path = tmp_path / "moving.mcap"
    write_synthetic(path, list(moving_loop(S, newcomer_reports=True)))
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                json.loads(message.data))
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics[wire.fusion_bank_key(V, "a")] == topics[wire.fusion_bank_key(V, "b")] == \
        "pac.Bank"
    assert topics["/pac/bank/slots"] == "pac.BankSlots"
    assert topics["/pac/bank/move"] == "pac.BankMoveDerived"
    assert wire.worker_report_key(V, "m1") in topics and "/pac/u_i/m1" in topics
    arrays, info = recording.recording_to_arrays(path)
    assert arrays["posterior"].shape == (1, S, 4) and arrays["bank_J"].shape == (1, S, 4)
    np.testing.assert_allclose(arrays["posterior"][0], [
        [posterior_at(k)[w] for w in WIDS] for k in range(S)], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(arrays["bank_J"][0], [
        [s.theta["J"] for s in (SLOTS if k <= MOVE.k else MOVED)] for k in range(S)])
    np.testing.assert_array_equal(arrays["bank_C"][0], np.full((S, 4), 150.0))
    assert arrays["alive"].all() and not arrays["missed"].any()
    assert info["hypotheses"] == [{"id": w, "J": THETA[w], "C": 150.0} for w in WIDS]
    assert info["bank"]["moves"] == [{
        "run": 0, "k": 2, "t_s": pytest.approx(0.2), "kind": "extend", "index": 0,
        "added": {"id": "m1", "J": 15360.0, "C": 150.0},
        "retired": {"id": "j1", "J": 2560.0, "C": 150.0}}]
    assert all(seg["true_id"] is None for seg in info["segments"])  # a slot is no hypothesis
    fixed = tmp_path / "fixed.mcap"
    write_synthetic(fixed, list(loop(S)))
    assert "bank_J" not in recording.recording_to_arrays(fixed)[0]


def test_recording_to_arrays_needs_a_measurement(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    write_synthetic(path, [(CTRL_A, control(0, 0.1))])
    with pytest.raises(recording.RecordingError, match="no valid measurement"):
        recording.recording_to_arrays(path)


def test_recorder_on_the_memory_bus(tmp_path: Path) -> None:
    net = MemoryNetwork()
    path = tmp_path / "mem.mcap"
    with net.bus() as plant_bus, net.bus() as rec_bus:
        rec = recording.Recorder(rec_bus, recording.RecordingWriter(path, vehicle=V)).start()
        try:
            token = plant_bus.declare_token(wire.alive_key(V, "plant", "plant"))
            for key, payload in loop(3):
                plant_bus.publish(key, payload)
            plant_bus.publish(wire.measurement_key("auv1"), b"another vehicle")
            token.close()
            assert rec.pump(timeout=1.0) == 3 * 7 + 2
        finally:
            rec.close()
    assert [e.topic for e in recording.read_recording(path)] == [k for k, _ in loop(3)]
    alive = [e.data["alive"] for e in
             recording.read_recording(path, kinds=(foxglove.KIND_LIVELINESS,))]
    assert alive == [True, False]
