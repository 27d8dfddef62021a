"""``pac run``'s configuration is checked before any process starts
(pac.deploy.run.RunConfig): fault
targets, actions and times, and real-time deadlines below the tick period; the command line
refuses a bad one with exit code 2 and a message naming it, without a traceback.

Reference: the names of ``pac.deploy.run.process_specs`` (the valid fault targets) and the tick
period dt / speed of the scenario (sim1: dt = 0.1 s)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pac import wire
from pac.bus import free_tcp_port
from pac.cli.main import main
from pac.core import scenario
from pac.deploy.run import (
    DistributedRun,
    Fault,
    RunConfig,
    RunConfigError,
    external_instructions,
    process_names,
    process_specs,
)

SC = scenario.load("sim1").with_duration(10.0)  # ticks at 0 ... 9.9 s


def cfg(**kw: object) -> RunConfig:
    return RunConfig(scenario=SC, out=Path("unused"), **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("router", [False, True])
def test_fault_targets_are_the_process_names(router: bool) -> None:
    c = cfg(router=router)
    specs = process_specs(c, Path("r.npz"))
    assert process_names(c) == [s.name for s in specs if not s.spare]  # spares: no target
    assert [s.name for s in specs if s.spare] == ["spare-1"]
    assert set(process_names(c)) == {"plant", "worker-j1", "worker-j2", "worker-j3",
                                     "worker-j4", "fusion-a", "fusion-b"} | (
        {"router"} if router else set())


@pytest.mark.parametrize(("fault", "match"), [
    (Fault("worker-j9", "kill", 5.0),
     r"worker-j9:kill@5: this run has no process 'worker-j9' \(targets: plant, worker-j1, "
     r"worker-j2, worker-j3, worker-j4, fusion-a, fusion-b\)"),
    (Fault("router", "kill", 5.0), r"no process 'router'"),
    (Fault("worker-j1", "kill", 500.0), r"worker-j1:kill@500: 500 s is outside the run"),
    (Fault("worker-j1", "kill", 9.95), r"outside the run \(its ticks are at 0 to 9.9 s\)"),
    (Fault("worker-j1", "stop", -1.0), r"worker-j1:stop@-1: -1 s is outside the run"),
    (Fault("worker-j1", "stop", float("nan")), r"nan s is outside the run"),
], ids=["unknown-worker", "no-router", "after-the-end", "between-last-tick-and-end",
        "negative", "nan"])
def test_bad_faults_are_refused(fault: Fault, match: str) -> None:
    with pytest.raises(RunConfigError, match=match):
        cfg(faults=(fault,))


def test_faults_inside_the_run_are_accepted() -> None:
    faults = (Fault("worker-j1", "kill", 0.0), Fault("fusion-b", "stop", 9.9),
              Fault("router", "kill-for-good", 3.0))
    assert cfg(faults=faults, router=True).faults == faults


def test_unknown_action_is_refused() -> None:
    with pytest.raises(ValueError, match=r"fault action 'explode': one of"):
        Fault("worker-j1", "explode", 5.0)


@pytest.mark.parametrize(("kw", "match"), [
    ({"speed": 4.0, "fusion_deadline": 0.1},
     r"fusion_deadline = 0.1 s: in real time it must be below the tick period "
     r"dt / speed = 0.1 / 4 = 0.025 s"),
    ({"speed": 4.0, "fusion_deadline": 0.025}, r"fusion_deadline = 0.025 s"),
])
def test_a_real_time_fusion_deadline_at_or_above_the_period_is_refused(
        kw: dict[str, float], match: str) -> None:
    with pytest.raises(RunConfigError, match=match):
        cfg(**kw)


def test_deadlines_below_the_period_and_lockstep_are_accepted() -> None:
    c = cfg(speed=4.0)  # defaults: half a tick and 0.9 tick
    assert (c.fusion_deadline_s, c.plant_deadline_s) == pytest.approx((0.0125, 0.0225))
    assert cfg(speed=1.0, fusion_deadline=0.099).period == 0.1
    # the plant may wait past the next tick (it then catches up: fusion closes stale ticks)
    assert cfg(speed=4.0, plant_deadline=1.0).plant_deadline_s == 1.0
    lock = cfg(speed=None, fusion_deadline=2.0, plant_deadline=5.0)  # no period
    assert lock.plant_deadline_s == 5.0


def pac(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``pac ARGV`` as a process of its own."""
    return subprocess.run([sys.executable, "-m", "pac.cli", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def pac_in_process(capsys: pytest.CaptureFixture[str], *argv: str
                   ) -> tuple[int | str | None, str]:
    """``pac ARGV`` through the CLI's ``main`` in this process: its exit code and stderr (the
    same code path as the process, without importing pac once more per case); argparse's
    refusals exit, as they do in the process."""
    try:
        code = main(list(argv))
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize(("command", "fault", "named"), [
    ("run", "worker-j9:kill@5", "worker-j9"),
    ("run", "worker-j1:kill@500", "500 s is outside the run"),
    ("run", "worker-j1:kill@-1", "-1 s is outside the run"),
    ("run", "worker-j1:explode@5", "fault action 'explode'"),
    ("demo", "fusion-z:stop@2", "fusion-z"),
])
def test_the_cli_refuses_a_bad_fault_before_starting_anything(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, fault: str,
        named: str) -> None:
    """Exit 2 (no process started: the run's directory, where the supervisor writes every
    process's log, is never made)."""
    out = tmp_path / "run"
    code, err = pac_in_process(capsys, command, "sim1", "--duration", "10", "--fault", fault,
                               "--out", str(out),
                               "--endpoint", f"tcp/127.0.0.1:{free_tcp_port()}")
    assert code == 2, err
    assert named in err and "Traceback" not in err, err
    if "worker-j9" in fault:
        assert "targets: plant, worker-j1, worker-j2, worker-j3, worker-j4" in err
    assert not out.exists()


def test_pac_run_as_a_process_refuses_a_bad_fault_without_a_traceback(tmp_path: Path) -> None:
    """The same refusal by a real ``pac`` process: exit 2 within the time it takes to import
    pac, one line naming the fault on stderr, nothing started."""
    out = tmp_path / "run"
    p = pac("run", "sim1", "--duration", "10", "--fault", "worker-j9:kill@5", "--out", str(out),
            "--endpoint", f"tcp/127.0.0.1:{free_tcp_port()}", cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert "worker-j9" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not out.exists()  # refused before anything started (3-8 s here: the imports)


@pytest.mark.parametrize(("argv", "named"), [
    (("run", "sim1", "--speed", "4", "--fusion-deadline", "0.1"),
     "fusion_deadline = 0.1 s: in real time it must be below the tick period"),
    (("fusion", "--id", "a", "sim1", "--run", "r1", "--speed", "4", "--deadline", "0.025"),
     "--deadline 0.025: in real time it must be below the tick period dt / speed = "
     "0.1 / 4 = 0.025 s"),
])
def test_the_cli_refuses_a_real_time_deadline_at_or_above_the_period(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: tuple[str, ...],
        named: str) -> None:
    out = tmp_path / "run"
    code, err = pac_in_process(capsys, *argv, *(("--out", str(out)) if argv[0] == "run" else ()),
                               "--connect" if argv[0] == "fusion" else "--endpoint",
                               f"tcp/127.0.0.1:{free_tcp_port()}")
    assert code == 2, err
    assert named in err and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("spares", [-1, True, 1.5])
def test_bad_spare_counts_are_refused(spares: object) -> None:
    with pytest.raises(RunConfigError, match=r"spares = "):
        cfg(spares=spares)


def test_no_spares_in_the_security_profile() -> None:
    c = cfg(secure=Path("certs"))
    assert not [s for s in process_specs(c, Path("r.npz")) if s.spare]


def test_a_moving_bank_with_secure_names_each_worker_by_its_slot() -> None:
    """In the security profile a moving bank's workers hold slots: worker i runs with
    ``--slot i`` (its keys and certificate ``worker-s<i>``), and a newcomer with the slot it
    takes from the retired worker (docs/security.md §12); the plain profile names none."""
    moving = scenario.load("sim3")
    plain = RunConfig(scenario=moving, out=Path("unused"))
    assert not plain.loop().slot_keys
    assert all("--slot" not in s.argv for s in process_specs(plain, Path("r")))
    c = RunConfig(scenario=moving, out=Path("unused"), secure=Path("certs"))
    assert c.loop().slot_keys and c.loop().worker_key_ids == ["s0", "s1", "s2", "s3"]
    specs = process_specs(c, Path("r"))
    slots = {s.name: s.argv[s.argv.index("--slot") + 1]
             for s in specs if s.name.startswith("worker-")}
    assert slots == {"worker-j1": "0", "worker-j2": "1", "worker-j3": "2", "worker-j4": "3"}
    # a dead worker's spare is told its slot, and opens that slot's session only then
    assert {s.name: s.ident for s in specs if s.group == "worker"} == {
        "worker-j1": "j1 s=0", "worker-j2": "j2 s=1", "worker-j3": "j3 s=2",
        "worker-j4": "j4 s=3", "spare-1": None}
    run = DistributedRun(c)
    spec = run.newcomer_spec(wire.BankSlot(id="m1", theta={"J": 1422.2, "C": 150.0}), 17, 3)
    argv = list(spec.argv)
    assert argv[argv.index("--id") + 1] == "m1" and argv[argv.index("--slot") + 1] == "3"
    assert spec.ident == "m1 J=1422.2 C=150.0 k=17 s=3"


def test_an_external_hypothesis_is_not_started_but_waited_for() -> None:
    c = cfg(external=("j2",))
    names = [s.name for s in process_specs(c, Path("r.npz"))]
    assert "worker-j2" not in names and "worker-j1" in names
    assert "worker-j2" not in process_names(c)  # no fault can target it
    assert c.plant_config(None).wait_workers == 4  # the plant's round trip counts j2 too
    text = external_instructions(c, Path("model.npz"))
    for key in ("pac/auv0/run", "pac/auv0/plant/measurement", "pac/auv0/plant/probe",
                "pac/auv0/alive/worker/j2", "pac/auv0/ready/worker/j2",
                "pac/auv0/worker/j2/report", "pac/auv0/fusion/*/state"):
        assert key in text
    assert c.run_id in text


@pytest.mark.parametrize(("external", "match"), [
    (("j9",), r"external = 'j9': not a hypothesis of scenario 'sim1' \(ids: j1, j2, j3, j4\)"),
    (("j2", "j2"), r"external = \['j2', 'j2'\]: an id twice"),
])
def test_a_bad_external_id_is_refused(external: tuple[str, ...], match: str) -> None:
    with pytest.raises(RunConfigError, match=match):
        cfg(external=external)


def test_a_fault_on_an_external_worker_is_refused() -> None:
    with pytest.raises(RunConfigError, match="this run has no process 'worker-j2'"):
        cfg(external=("j2",), faults=(Fault("worker-j2", "kill", 5.0),))
