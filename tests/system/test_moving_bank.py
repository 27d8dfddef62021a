"""A bank that moves, for real: a lockstep ``pac run`` of a moving scenario in which the
newcomers are started and the retired workers stopped as OS processes by pid.

References: the moving-bank rule ``pac.core.moving`` (its decisions replayed on the recorded
posterior) and the conventions of docs/protocol.md §6.9; the in-process engine
(``pac.engine.simulate``) for the same seed is the reference trajectory (a lockstep run with a
moving bank equals it to 1e-9, as a fixed bank's does: docs/architecture.md §1); for what an
observer records and shows, the plant's own record.
"""

from __future__ import annotations

import ast
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from procs import LAUNCH, Procs, gone

from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port, free_tcp_ports
from pac.cli import monitor
from pac.core import moving, scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig
from pac.engine.simulate import simulate
from pac.observe import recording
from pac.observe.telemetry import Observer

pytestmark = pytest.mark.slow
TIMEOUT = 90.0

#: sim2's numbers, the truth at 6·J0 from 10 s: beyond the bank J0·{1, 2, 3, 4}, so the rule
#: extends it past 4·J0 (step 1.5: 6·J0) once 4·J0 has led for the dwell.
MOVING = """
name = "moving"
dt = 0.1
duration = 30.0
[plant]
J_nominal = 2560.0
[hypotheses]
J_factors = [1.0, 2.0, 3.0, 4.0]
ids = ["j1", "j2", "j3", "j4"]
[[truth]]
t_start = 0.0
J = 2560.0
[[truth]]
t_start = 10.0
J = 15360.0
[bank]
moving = true
dwell = 1.0
"""


def config(tmp_path: Path, **kw: object) -> RunConfig:
    path = tmp_path / "moving.toml"
    path.write_text(MOVING)
    sc = scenario.load(path)
    return RunConfig(scenario=sc, out=tmp_path / "run",  # type: ignore[arg-type]
                     endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", speed=None, seed=3, **kw)


def replay(sc: scenario.Scenario, posterior: np.ndarray) -> list[moving.Move]:
    """The rule's moves on the recorded posterior per slot (slot order), tick by tick."""
    state, moves = moving.BankState.initial(sc.hypotheses), []
    for k, p in enumerate(posterior):
        state, mv = moving.decide(state, k, np.nan_to_num(p).tolist(), sc.bank, sc.dt)
        if mv is not None:
            moves.append(mv)
    return moves


def test_lockstep_moving_bank_starts_and_retires_workers(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    with DistributedRun(cfg) as dr:
        assert dr.wait(timeout=TIMEOUT) == 0
        sup = dr.supervisor
        assert sup is not None
        assert dr.bank is not None
        moves = dict(dr.bank.moves)
        assert moves, "the bank did not move"
        for m in moves.values():  # newcomers are real processes (which end with the run:
            # docs/protocol.md §7), retired ones exited
            assert m["pid"] is not None and \
                sup.state(f"worker-{m['added']['id']}") in ("running", "finished")
            assert m["retired_pid"] is None or gone(m["retired_pid"]) or \
                sup.state(f"worker-{m['retired']['id']}") != "running"
    sim = dr.result()
    sc = cfg.scenario
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and sim["alive"].sum(axis=-1).min() >= 3
    assert not any(loop["rejected"].values()), loop["rejected"]  # the replicas' Banks included
    recorded = replay(sc, sim["posterior"][0])
    assert [(m.k, m.index, m.added.id, m.added.J) for m in recorded] == [
        (m["k"], m["index"], m["added"]["id"], m["added"]["J"]) for m in
        sorted(moves.values(), key=lambda m: m["k"])]
    assert [m["k"] for m in sim.summary["bank"]["moves"]] == [m.k for m in recorded]
    first = recorded[0]
    assert first.added.J == pytest.approx(4 * 2560.0 * 1.5) and first.k > sc.tick_of(10.0)
    # the record: slot θ per tick changes at k + 1 of each move
    J = sim["bank_J"][0]
    assert J[first.k, first.index] == first.retired.J
    assert J[first.k + 1, first.index] == first.added.J
    # the newcomer entered at about the floor at k + 1
    assert sim["posterior"][0, first.k + 1, first.index] < 10 * sc.floor
    # the engine with the same conventions (being written alongside): the same trajectory
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False).arrays
    before = slice(0, first.k + 1)  # up to the first move the bank is the scenario's
    for key in ("z", "u", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key][:, before], ref[key][:, before], rtol=0,
                                   atol=1e-9, err_msg=key)
    for key in ("z", "u", "x_true", "x_hat", "posterior", "bank_J", "bank_C"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)


EXAMPLES = Path(__file__).parents[2] / "examples"


def test_lockstep_of_the_dc_motors_moving_bank_equals_the_engine(tmp_path: Path) -> None:
    """Another model's moving bank distributed (docs/models.md, "A bank that moves"): the DC
    motor of examples/dc_motor (θ = (J, b), n = 2), its Bank naming J and b, 1 s (the engine
    moves J past the bank's edge at about tick 25): ``pac run --lockstep`` == pac simulate
    --mc 1 with the same seed to 1e-9, the bank's θ per slot over time included; the newcomer
    is a real process started with ``--theta J=…,b=…``, the moves as the engine's."""
    folder = tmp_path / "motor"
    shutil.copytree(EXAMPLES / "dc_motor", folder)
    sc = scenario.load(folder / "dc_motor_moving.toml", duration=1.0)
    moves = assert_lockstep_equals_the_engine(tmp_path, sc, seed=3)
    assert all(m["added"]["theta"]["b"] == 0.1 for m in moves)


def test_lockstep_of_a_moving_bank_of_two_outputs_equals_the_engine(tmp_path: Path) -> None:
    """A moving bank measuring p = 2 outputs distributed: remus-depth-pitch (depth and pitch,
    its Measurements' z 2-vectors) with a true I_yy = 20.7 beyond its bank I_yy = {3.45 …
    13.8} and a dwell of 1 s, 3 s (the engine extends I_yy to 13.8 · 1.5 at tick 18, seed 6):
    ``pac run --lockstep`` == pac simulate --mc 1 with the same seed to 1e-9, the moves as the
    engine's."""
    text = (Path(scenario.__file__).parent / "scenarios" / "remus-depth-pitch.toml").read_text()
    path = tmp_path / "two.toml"
    path.write_text(text.replace("Iyy = 6.9\nzg", "Iyy = 20.7\nzg").replace(
        "[command]", "[bank]\nmoving = true\ndwell = 1.0\n\n[command]"))
    sc = scenario.load(path, duration=3.0)
    moves = assert_lockstep_equals_the_engine(tmp_path, sc, seed=6)
    assert [m["added"]["theta"]["Iyy"] for m in moves] == [13.8 * 1.5]  # one step beyond


def assert_lockstep_equals_the_engine(tmp_path: Path, sc: scenario.Scenario, seed: int
                                      ) -> list[dict[str, object]]:
    """A lockstep run of another model's moving bank equals the engine (its moves, every
    newcomer a real process by pid, the arrays to 1e-9); returns the engine's moves."""
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=None, seed=seed,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with DistributedRun(cfg) as dr:
        assert dr.wait(timeout=TIMEOUT) == 0
        assert dr.bank is not None and dr.supervisor is not None
        started = dict(dr.bank.moves)
        for m in started.values():
            assert m["pid"] is not None
    sim = dr.result()
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False)
    moves: list[dict[str, object]] = ref.summary["bank"]["moves"]
    assert moves
    assert sim.summary["bank"]["moves"] == moves
    assert {m["added"]["id"]: m["added"] for m in moves} == {
        wid: m["added"] for wid, m in started.items()}
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and loop["fallback_ticks"] == 0
    assert not any(loop["rejected"].values()), loop["rejected"]
    assert "bank_J" not in sim.arrays
    assert sim["bank_theta"].shape == (1, sc.steps, len(sc.hypotheses), len(sc.model.parameters))
    for key in ("z", "u", "x_true", "x_hat", "posterior", "bank_theta"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    return moves


def test_a_worker_killed_while_the_bank_moves(tmp_path: Path) -> None:
    """j2 SIGKILLed at 12 s, about the first move: the run finishes, the killed worker is
    back, and a tick is missed at most as in the fault tests (lockstep: none)."""
    cfg = config(tmp_path, faults=(Fault("worker-j2", "kill", 12.0),))
    with DistributedRun(cfg) as dr:
        assert dr.wait(timeout=TIMEOUT) == 0
        assert dr.bank is not None and dr.bank.moves
    sim = dr.result()
    loop = sim.summary["loop"]
    assert loop["ticks"] == cfg.scenario.steps and loop["missed_ticks"] == 0
    assert loop["restarts"]["worker-j2"] >= 1




def test_launch_starts_each_newcomer_on_the_host_of_the_retired_worker(tmp_path: Path) -> None:
    """Two `pac launch` hosts on loopback (west: plant, fusion a, j1, j2 and a spare; east:
    fusion b, j3, j4, no spare) run the moving scenario in lockstep: each move's newcomer is
    started by the launcher of the host whose worker it retires (the host the move frees a
    slot on) — a spare on west, a fresh `pac worker --theta` on east —, the retired worker is
    stopped, and the plant finishes its scenario without a missed tick."""
    (tmp_path / "moving.toml").write_text(MOVING)
    west, east, plant, fusion_a, fusion_b = free_tcp_ports(5)
    (tmp_path / "two.toml").write_text(f"""
[scenario]
name = "moving.toml"
run = "two-hosts"
mode = "lockstep"
[hosts.west]
address = "127.0.0.1"
listen = "tcp/127.0.0.1:{west}"
plant = true
fusion = ["a"]
workers = ["j1", "j2"]
ports = [{plant}, {fusion_a}]
[hosts.east]
address = "127.0.0.1"
listen = "tcp/127.0.0.1:{east}"
fusion = ["b"]
workers = ["j3", "j4"]
spares = 0
ports = [{fusion_b}]
""")
    procs = Procs(tmp_path)
    hosts = {"west": ("j1", "j2"), "east": ("j3", "j4")}
    try:
        for host in hosts:
            (tmp_path / host).mkdir()
            procs.start(host, [sys.executable, "-c", LAUNCH, str(tmp_path / "two.toml"),
                               "--host", host, "--log-dir", str(tmp_path / host)])
        plant_log = tmp_path / "west" / "plant.log"
        end = time.monotonic() + TIMEOUT
        while "plant done: " not in (plant_log.read_text() if plant_log.exists() else ""):
            assert time.monotonic() < end, "the plant did not finish"
            assert all(p.poll() is None for p in procs.procs.values()), "a launcher exited"
            threading.Event().wait(0.2)
        done = plant_log.read_text().split("plant done: ", 1)[1].splitlines()[0]
    finally:
        procs.stop_all()
    stats = ast.literal_eval(done)
    assert stats["ticks"] == 300 and stats["missed_ticks"] == 0, stats
    moves = stats["bank_moves"]
    assert moves, "the bank did not move"
    owner = {wid: host for host, ids in hosts.items() for wid in ids}
    for m in moves:
        added, retired = m["added"]["id"], m["retired"]["id"]
        host = owner[retired]
        owner[added] = host  # a newcomer retired later is its host's too
        launcher = procs.stderr(host)
        assert f"bank move of tick {m['k']}: {added} " in launcher, (host, m)
        other = "east" if host == "west" else "west"
        assert f"bank move of tick {m['k']}: {added} " not in procs.stderr(other)
        assert (tmp_path / host / f"worker-{added}.log").exists() or \
            f"takes over as {added}" in "".join(
                p.read_text() for p in (tmp_path / host).glob("spare-*.log"))
        assert f"worker {retired} stopping" in "".join(
            p.read_text() for p in (tmp_path / host).glob("*.log"))
    # lockstep: the engine's moves for seed 0 — j4 (east), then m1 (east), then j1 (west)
    assert {owner[m["retired"]["id"]] for m in moves} == {"west", "east"}


def test_a_recording_and_a_monitor_of_the_moving_bank(tmp_path: Path) -> None:
    """A recorder and a monitor's view in this process attached to the run's hub: the
    recording holds the replicas' Banks under pac.Bank and rebuilds the plant's per-slot
    record (posterior, alive, bank_J, bank_C, the moves); the view names the newcomers as
    the bank's and the retired workers as retired, nothing rejected."""
    cfg = config(tmp_path)
    out = tmp_path / "loop.mcap"
    stop = threading.Event()
    with DistributedRun(cfg) as dr, ZenohBus(client_config(cfg.endpoint)) as bus:
        rec = recording.Recorder(bus, recording.RecordingWriter(out)).start()
        obs = Observer(bus).start()

        def pump() -> None:
            while not stop.is_set():
                rec.pump(0.05)
                obs.pump(0.0)

        pumping = threading.Thread(target=pump, name="observers")
        pumping.start()
        try:
            assert dr.wait(timeout=TIMEOUT) == 0
            assert dr.bank is not None and dr.bank.moves
        finally:
            stop.set()
            pumping.join(timeout=30)
        meas = wire.measurement_key(wire.DEFAULT_VEHICLE)
        for _ in range(100):  # the last samples still on their way (bounded)
            if rec.writer.counts.get(meas, 0) >= cfg.scenario.steps:
                break
            rec.pump(0.05)
        obs.pump(0.0)
        rec.close()
        obs.close()
    sim = dr.result()
    view = obs.view
    retired = sorted(m["retired"]["id"] for m in sim.summary["bank"]["moves"])
    assert view.moves_total == len(sim.summary["bank"]["moves"]) and view.rejected_total == 0
    assert sorted(h.wid for h in view.hypotheses.values() if h.retired_k is not None) == retired
    assert all(monitor.token_state(view, "worker", w) == "retired" for w in retired)
    assert view.bank is not None
    assert [s.theta["J"] for s in view.bank.slots] == sim["bank_J"][0, -1].tolist()  # last bank
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert all(c.schema_id != 0 for c in summary.channels.values())
    assert {summary.schemas[c.schema_id].name for c in summary.channels.values()
            if c.topic.endswith("/bank")} == {"pac.Bank"}
    arrays, summ = recording.recording_to_arrays(out, cfg.scenario)
    k0 = summ["first_tick"]
    for key in ("posterior", "bank_J", "bank_C"):
        np.testing.assert_allclose(arrays[key][0], sim[key][0, k0:], rtol=0, atol=1e-12,
                                   err_msg=key)
    np.testing.assert_array_equal(arrays["alive"], sim["alive"][k0:])
    assert summ["bank"]["moves"] == sim.summary["bank"]["moves"]
