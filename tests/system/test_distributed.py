"""The distributed loop for real: separate OS processes (plant, one worker per hypothesis,
fusion replicas) over Zenoh on a loopback port of their own, real signals by pid.

References: the in-process engine (``pac.engine.simulate``) for the same seed is the reference
trajectory (docs/architecture.md §1: lockstep without faults reproduces it to 1e-9); fault
semantics are
docs/architecture.md §7's.
"""

from __future__ import annotations

import json
import shutil
import signal
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import PAC_SCRIPT, assert_valid_summary
from procs import Procs

import pac
from pac import wire
from pac.bus import ZenohBus, client_config, free_tcp_port
from pac.core import scenario
from pac.deploy.run import DistributedRun, Fault, RunConfig, run
from pac.engine import outputs
from pac.engine.simulate import simulate
from pac.observe import foxglove, recording

pytestmark = pytest.mark.slow

TIMEOUT = 120.0  # bound on one whole run [s]


def config(tmp_path: Path, name: str, duration: float, *, paced: bool = False,
           **kw: object) -> RunConfig:
    """Lockstep, or ``paced``: real time at 2x (50 ms ticks) so that a restarted process (about
    2 s to start) rejoins within the run, fusion's deadline 40 ms (below the tick, as real time
    requires), and a 1 s plant deadline so that the pacing, not a busy CI machine, decides the
    timing (the plant then catches up; fusion closes a tick once a newer one is in)."""
    sc = scenario.load(name).with_duration(duration)
    mode: dict[str, object] = (
        {"speed": 2.0, "plant_deadline": 1.0, "fusion_deadline": 0.04}
        if paced else {"speed": None})
    return RunConfig(scenario=sc, out=tmp_path / "run",  # type: ignore[arg-type]
                     endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", **{**mode, **kw})


def reference(cfg: RunConfig) -> dict[str, np.ndarray]:
    return simulate(cfg.scenario, mc=1, seed=cfg.seed, compare=False).arrays


def kill_tick(sim_arrays: dict[str, np.ndarray], fault: dict[str, float]) -> int:
    """The tick in flight when the signal was sent: the last one published before it."""
    k = np.searchsorted(sim_arrays["published_monotonic"], fault["sent_monotonic"]) - 1
    return max(0, int(k))


def test_lockstep_reproduces_the_in_process_engine(tmp_path: Path) -> None:
    """Fault-free lockstep == pac simulate --mc 1 with the same seed, to 1e-9
    (docs/architecture.md §1);
    sim2 over 40 s includes the change of J at 30 s."""
    cfg = config(tmp_path, "sim2", 40.0, seed=5)
    sim = run(cfg, timeout=TIMEOUT)
    ref = reference(cfg)
    for key in ("z", "u", "u_desired", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    assert sim.summary["engine"] == "distributed"
    assert sim["alive"].all()
    loop = sim.summary["loop"]
    assert loop["ticks"] == cfg.scenario.steps and loop["missed_ticks"] == 0
    assert sim.summary["segments"] and all(
        s["time_to_p90_s"] is not None for s in sim.summary["segments"])
    assert (tmp_path / "run" / "runs.npz").is_file()
    _, written = outputs.read(tmp_path / "run")
    assert written == json.loads(json.dumps(sim.summary))
    assert_valid_summary(written)  # docs/summary.schema.json
    # every worker and replica wrote its refusals at exit, and a healthy loop has none
    services = [f"worker-{w}" for w in cfg.scenario.hypothesis_ids] + ["fusion-a", "fusion-b"]
    assert loop["services_rejected"] == loop["refused_measurements"] == {
        n: {} for n in services}
    back = pac.load(tmp_path / "run")  # the directory `pac run --out` writes, read in Python
    assert sorted(back.arrays) == sorted(sim.arrays) and back.summary == sim.summary
    for key in sim.arrays:
        np.testing.assert_array_equal(back[key], sim[key], err_msg=key)
    assert back.to_dataframe()["alive"].all()
    assert {"missed", "fallback", "latency_s"} <= set(back.ticks_dataframe().columns)


EXAMPLES = Path(__file__).parents[2] / "examples"


@pytest.mark.parametrize(("spec", "duration"), [("dc_motor", 1.0), ("heading-nonlinear", 4.0),
                                                ("remus-depth-pitch", 2.0)],
                         ids=["dc-motor-from-a-temporary-folder", "nonlinear-truth",
                              "two-outputs"])
def test_lockstep_of_another_model_reproduces_the_engine(tmp_path: Path, spec: str,
                                                         duration: float) -> None:
    """Another model's loop (docs/models.md, "Distributed loop") == pac simulate --mc 1 with
    the same seed, to 1e-9 (docs/architecture.md §1): the DC motor of examples/dc_motor, its
    factory a file beside the scenario in a folder of its own (n = 2), and the paper's
    heading under the nonlinear truth, which the plant process integrates as the engine
    does, and REMUS depth measuring depth and pitch (p = 2: z a pair on the wire). runs.npz
    follows the model's n and p, summary.json is valid. The DC motor's and REMUS's loops are
    recorded by a `pac record --scenario` process: its channels name the motor's angle and
    states (docs/foxglove.md, "Another model") and carry the run's truth and estimates, and
    REMUS's measured depth and pitch each on a channel of its own."""
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    mcap = tmp_path / "loop.mcap"
    if spec == "dc_motor":
        folder = tmp_path / "motor"
        shutil.copytree(EXAMPLES / "dc_motor", folder)
        spec = str(folder / "dc_motor.toml")
    if spec != "heading-nonlinear":
        procs.start("record", [str(PAC_SCRIPT), "record", "--out", str(mcap),
                               "--scenario", spec, "--connect", endpoint])
        procs.wait_for("record", r"waiting for the loop's hub", timeout=60)
    sc = scenario.load(spec, duration=duration)
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=None, seed=5,
                    endpoint=endpoint)
    try:
        sim = run(cfg, timeout=TIMEOUT)
        if "record" in procs.procs:
            procs.procs["record"].send_signal(signal.SIGINT)
            assert procs.procs["record"].wait(timeout=60) == 0, procs.text("record")
    finally:
        procs.stop_all()
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False)
    assert sim["x_hat"].shape == sim["x_true"].shape == (1, sc.steps, sc.model.n)
    for key in ("z", "u", "u_desired", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and loop["fallback_ticks"] == 0
    assert not any(loop["services_rejected"].values())
    assert_valid_summary(outputs.read(tmp_path / "run")[1])
    # the identification per segment and per parameter is the engine's (docs/outputs.md):
    # the same hypotheses and times, the posterior and control errors to 1e-9 as above
    for got, want in zip(sim.summary["segments"], ref.summary["segments"], strict=True):
        assert got.keys() == want.keys()
        for key, value in want.items():
            if isinstance(value, float) and key not in ("t_start_s",):
                assert got[key] == pytest.approx(value, rel=0, abs=1e-9), key
            else:
                assert got[key] == value, key
    derived = list(recording.read_recording(mcap, kinds=(foxglove.KIND_DERIVED,))
                   ) if mcap.exists() else []
    if sc.model.p == 2:
        assert sim["z"].shape == (1, sc.steps, 2)
        for j, (topic, field_) in enumerate((("/pac/depth/measured", "m"),
                                             ("/pac/pitch/measured", "rad"))):
            z = {e.data["k"]: e.data[field_] for e in derived if e.topic == topic}
            assert [z[k] for k in range(sc.steps)] == sim["z"][0, :, j].tolist(), topic
    elif derived:
        angle = {e.data["k"]: e.data["deg"] for e in derived if e.topic == "/pac/angle/truth"}
        states = {e.data["k"]: e.data["x"] for e in derived
                  if e.topic == "/pac/state/estimate"}
        assert sorted(angle) == sorted(states) == list(range(sc.steps))
        assert [angle[k] for k in range(sc.steps)] == sim["x_true"][0, :, 0].tolist()
        assert [[states[k]["angle"], states[k]["rate"]] for k in range(sc.steps)] == sim[
            "x_hat"][0].tolist()
        assert not any(e.topic.startswith("/pac/heading/") for e in derived)


def test_lockstep_with_actuator_limit_reproduces_the_engine(tmp_path: Path,
                                                           write_scenario) -> None:
    """[plant] u_max = 2 V: the plant saturates what it applies and records it (the fused u on
    the wire stays unsaturated), the workers filter with that u_applied, and lockstep equals
    pac simulate --mc 1 with the same limit to 1e-9, cost included."""
    sc = scenario.load(write_scenario({"plant": {"u_max": 2.0}, "duration": 8.0}))
    cfg = RunConfig(scenario=sc, out=tmp_path / "run", speed=None, seed=5,
                    endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    sim = run(cfg, timeout=TIMEOUT)
    ref = simulate(sc, mc=1, seed=cfg.seed, compare=False)
    for key in ("z", "u", "u_desired", "x_true", "x_hat", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    assert np.abs(sim["u"]).max() <= 2.0 and np.mean(np.abs(sim["u"]) == 2.0) > 0.05
    assert sim.summary["loop"]["missed_ticks"] == 0
    assert sim.summary["cost"]["adaptive"]["mean"] == pytest.approx(
        ref.summary["cost"]["adaptive"]["mean"], rel=1e-9)


@pytest.mark.parametrize(("wid", "spares"), [("j1", 1), ("j3", 0)],
                         ids=["true-model-spare", "wrong-model-fresh-start"])
@pytest.mark.serial
def test_sigkill_a_worker_it_leaves_is_restarted_and_rejoins(tmp_path: Path, wid: str,
                                                            spares: int) -> None:
    """SIGKILL mid-run: no control tick missed, the worker leaves the posterior within 2 ticks,
    every posterior sums to 1, and it rejoins: taken over by the spare (back within 20 ticks,
    1 s of wall time; its reports plausible from the first, so no fusion counts one
    implausible), or restarted afresh by the supervisor."""
    # 200 ticks, 10 s of wall time: the kill at tick 30, then 8.5 s for a restart (~2 s)
    cfg = config(tmp_path, "sim1", 20.0, paced=True, spares=spares,
                 faults=(Fault(f"worker-{wid}", "kill", 3.0),))
    sim = run(cfg, timeout=TIMEOUT)
    i = cfg.scenario.hypothesis_ids.index(wid)
    alive = sim["alive"][:, i]
    loop = sim.summary["loop"]
    assert loop["missed_ticks"] == 0 and not sim["missed"].any()
    k = kill_tick(sim.arrays, loop["faults"][0])
    left = k + np.flatnonzero(~alive[k:k + 3])  # it leaves the posterior within 2 ticks...
    if left.size:
        back = np.flatnonzero(alive[left[0]:])
        assert back.size, "it never rejoined"
        k_back = int(left[0] + back[0])
        if spares:
            assert back[0] <= 20, f"the spare took {back[0]} ticks to be back"
    else:  # ...unless the spare reported in its name before fusion's deadline
        assert spares, "the killed worker never left the posterior"
        k_back = k
    np.testing.assert_allclose(sim["posterior"][0].sum(axis=1), 1.0, atol=1e-9)
    assert (sim["posterior"][0][~sim["alive"]] == 0).all()
    assert loop["restarts"][f"worker-{wid}"] >= 1
    # for good: out of the posterior no more than the others (a loaded machine makes any
    # worker miss fusion's deadline now and then)
    after = sim["alive"][k_back:]
    others = max(int((~after[:, j]).sum()) for j in range(after.shape[1]) if j != i)
    assert int((~after[:, i]).sum()) <= others + 2, "it did not rejoin for good"
    if spares:
        for fid in cfg.fusion_ids:
            log_text = (cfg.out / "logs" / f"fusion-{fid}.log").read_text()
            assert "implausible {}" in log_text, log_text[-2000:]
    if wid == "j1":  # the truth re-enters at the floor and wins the posterior back
        assert sim["posterior"][0, -1, i] > 0.9


def test_true_model_killed_for_good_moves_to_the_nearest_hypothesis(tmp_path: Path) -> None:
    """With J0's worker gone for good the posterior settles on 2·J0 (the nearest model, paper
    §III) and the heading stays under control. Bound measured: the heading rms error against
    the command is within 10 % of the fault-free in-process run (measured ≈ 1.0x)."""
    cfg = config(tmp_path, "sim1", 40.0, seed=2,
                 faults=(Fault("worker-j1", "kill-for-good", 5.0),))
    sim = run(cfg, timeout=TIMEOUT)
    ids = cfg.scenario.hypothesis_ids
    k = kill_tick(sim.arrays, sim.summary["loop"]["faults"][0])
    post = sim["posterior"][0]
    assert not sim["alive"][k + 2:, ids.index("j1")].any()
    settled = slice(k + 100, None)  # 10 s after the kill
    assert post[settled, ids.index("j2")].mean() > 0.9
    assert sim.summary["loop"]["missed_ticks"] == 0
    ref = reference(cfg)
    err = np.sqrt(np.mean((sim["x_true"][0, k:, 0] - sim["psi_cmd"][k:]) ** 2))
    err_ref = np.sqrt(np.mean((ref["x_true"][0, k:, 0] - ref["psi_cmd"][k:]) ** 2))
    assert err < 1.1 * err_ref, (err, err_ref)
    assert np.abs(sim["x_true"][0, :, 0]).max() < 15.0  # ±10° commands, no divergence


@pytest.mark.serial
def test_sigstop_excluded_by_the_deadline_then_resynchronizes(tmp_path: Path) -> None:
    """SIGSTOP: the token stays, so fusion's deadline excludes the worker each tick while
    control keeps flowing; SIGCONT: it hands off from the fused state and rejoins."""
    faults = (Fault("worker-j3", "stop", 2.0), Fault("worker-j3", "cont", 4.0))
    # 100 ticks, 5 s of wall time: 40 ticks stopped, then 3 s for the hand-off (no restart)
    cfg = config(tmp_path, "sim1", 10.0, paced=True, fusion_deadline=0.03, faults=faults)
    sim = run(cfg, timeout=TIMEOUT)
    loop = sim.summary["loop"]
    alive = sim["alive"][:, cfg.scenario.hypothesis_ids.index("j3")]
    k_stop = kill_tick(sim.arrays, loop["faults"][0])
    k_cont = kill_tick(sim.arrays, loop["faults"][1])
    assert loop["missed_ticks"] == 0 and loop["ticks"] == cfg.scenario.steps
    assert not alive[k_stop + 2:k_cont].any()
    assert alive[k_stop + 2:].any() and alive[-1], "it did not rejoin after SIGCONT"
    assert loop["restarts"]["worker-j3"] == 0  # stopped, not dead
    np.testing.assert_allclose(sim["posterior"][0].sum(axis=1), 1.0, atol=1e-9)


@pytest.mark.serial
def test_every_worker_gone_fallback_flagged_plant_keeps_going(tmp_path: Path) -> None:
    faults = tuple(Fault(f"worker-j{i}", "kill-for-good", 2.0) for i in range(1, 5))
    cfg = config(tmp_path, "sim1", 6.0, fusion_deadline=0.02, faults=faults)
    sim = run(cfg, timeout=TIMEOUT)
    loop = sim.summary["loop"]
    k = kill_tick(sim.arrays, loop["faults"][-1])
    assert loop["ticks"] == cfg.scenario.steps and loop["missed_ticks"] == 0
    assert sim["fallback"][k + 3:].all() and not sim["fallback"][:k].any()
    assert (sim["u"][0, k + 3:] == 0.0).all()  # the documented safe fallback
    assert loop["fallback_ticks"] >= cfg.scenario.steps - k - 3


def garbage(run_id: str, vehicle: str, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """Malformed, wrong-type, non-finite, stale, far-future, duplicate and wrong-run payloads
    on every key the loop subscribes to. (A well-formed control for the current tick with the
    right run id is not garbage but a forgery: the secure profile's access control is what
    refuses it.)"""
    keys = [wire.measurement_key(vehicle), wire.progress_key(vehicle), wire.truth_key(vehicle),
            wire.heading_cmd_key(vehicle), wire.worker_report_key(vehicle, "j1"),
            wire.worker_report_key(vehicle, "j9"), wire.fusion_control_key(vehicle, "a"),
            wire.fusion_control_key(vehicle, "zz")]
    good_meas = {"v": 5, "run": run_id, "epoch": 1, "k": 0, "t": 0.0, "z": 0.0, "u_applied": 0.0,
                 "psi_cmd": 0.0}
    report = {"v": 5, "run": run_id, "epoch": 1, "k": 0, "wid": "j1", "theta": {"J": 2560.0},
              "loglik": 0.0, "u": 0.0, "x": [0.0, 0.0, 0.0],
              "P": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]}
    control = {"v": 5, "run": run_id, "epoch": 1,
        "k": 0, "fid": "a", "u": 1e6, "posterior": {"j1": 1.0},
               "x": [0.0, 0.0, 0.0], "alive": ["j1"], "missing": [], "fallback": False,
               "rejected": 0}
    bodies = [
        rng.bytes(int(rng.integers(0, 200))),
        msgpack.packb([1, 2, 3]),
        msgpack.packb({**good_meas, "z": float("nan")}),
        msgpack.packb({**good_meas, "z": "north"}),
        msgpack.packb({**good_meas, "run": "other-run"}),
        msgpack.packb({**good_meas, "v": 99}),
        msgpack.packb({**good_meas, "k": 10**8}),  # far-future tick, right run id
        msgpack.packb({**good_meas, "k": True}),
        msgpack.packb({**report, "loglik": float("inf")}),
        msgpack.packb({**report, "k": 10**8}),
        msgpack.packb({**report, "run": "other-run"}),
        msgpack.packb({**control, "k": 10**8}),  # never the current tick
        msgpack.packb({**control, "u": float("nan")}),
        msgpack.packb({**control, "run": "other-run"}),
        msgpack.packb({**control, "k": 0, "run": run_id[::-1]}),  # another run's tick 0
    ]
    out = [(key, body) for key in keys for body in bodies]
    # A valid heading command is an operator's legitimate input, not garbage: keep only the
    # ones the plant must refuse on that key.
    cmd = wire.heading_cmd_key(vehicle)
    return [(k, b) for k, b in out if k != cmd or wire.try_decode(
        wire.decode_heading_command, b, None, run=run_id) is None]


def test_garbage_on_every_key_is_rejected_and_the_loop_is_unaffected(tmp_path: Path) -> None:
    """While a lockstep run goes, a foreign peer sprays bad payloads on every subscribed key:
    the run still reproduces the in-process engine to 1e-9, and rejections are counted."""
    # Generous deadlines: the spray costs every process CPU time, and this test is about what
    # gets in, not about timing (a late report would be excluded, and the run would differ).
    cfg = config(tmp_path, "sim1", 20.0, seed=4, fusion_deadline=2.0, plant_deadline=5.0)
    rng = np.random.default_rng(0)
    sent = 0
    stop = threading.Event()
    with DistributedRun(cfg) as dr:
        bus = ZenohBus(client_config(cfg.endpoint))  # a client of the hub reaches every key
        try:
            def spray() -> None:
                nonlocal sent
                while not stop.is_set() and sent < 20_000:
                    for key, body in garbage(cfg.run_id, cfg.vehicle, rng):
                        bus.publish(key, body)
                        sent += 1
                    stop.wait(0.01)

            # During the run: once every process holds the loop's state (a process that has
            # seen nothing yet trusts the first well-formed tick; see docs/protocol.md).
            assert dr.wait_tick(5, timeout=TIMEOUT)
            sprayer = threading.Thread(target=spray, daemon=True)
            sprayer.start()
            try:
                assert dr.wait(timeout=TIMEOUT) == 0
            finally:
                stop.set()
                sprayer.join(10)
        finally:
            bus.close()
    sim = dr.result()
    ref = reference(cfg)
    for key in ("z", "u", "x_true", "posterior"):
        np.testing.assert_allclose(sim[key], ref[key], rtol=0, atol=1e-9, err_msg=key)
    assert sent > 500
    loop = sim.summary["loop"]
    assert int(sim["fusion_rejected"].sum()) > 0
    assert sum(loop["rejected"].values()) > 0  # the plant's own rejections
    assert loop["missed_ticks"] == 0
