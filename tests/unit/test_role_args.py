"""Each role's command line, built from its config and read back by the ``pac`` command: config
-> argv (``pac.plant.command``, ``pac.workers.command``, ``pac.fusion.command``,
``pac.runtime.router_argv``, ``pac.cli.run.argv``) -> ``pac``'s own parser -> the same config,
over lockstep and real time, spares, the security profile, explicit and default deadlines,
shortened and lengthened scenarios; every option of every command that starts or joins a loop
is its config's field, in its help; and what ``pac run`` and launch manifests launch is what
they configured.

Reference: the config itself (a round trip must give it back field for field), and the
services' default deadlines of docs/architecture.md §7, which every path applies: in lockstep
1 s (fusion) and 2 s (plant), in real time half a tick and 0.9 tick.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pac import runtime
from pac.bus import BusConfig
from pac.cli import chaos as chaos_command
from pac.cli import demo as demo_command
from pac.cli import run as run_command
from pac.cli.foxglove import FoxgloveConfig
from pac.cli.main import build_parser
from pac.cli.monitor import MonitorConfig
from pac.cli.plant import PlantOutputs
from pac.core import checks, scenario
from pac.deploy import manifest
from pac.deploy.chaos import KINDS, ChaosConfig
from pac.deploy.run import Fault, RunConfig, process_specs, service_stats_path
from pac.fusion import command as fusion_command
from pac.fusion import service as fusion_service
from pac.fusion.service import FusionConfig
from pac.observe.recording import RecordConfig
from pac.plant import command as plant_command
from pac.plant import service as plant_service
from pac.plant.service import PlantConfig
from pac.runtime import LoopRef, RouterConfig
from pac.workers import command as worker_command
from pac.workers.service import WorkerConfig, parse_spare_line, spare_line

REPO = Path(__file__).resolve().parents[2]
PARSER = build_parser()
READ = {"plant": plant_command.config, "worker": worker_command.config,
        "fusion": fusion_command.config, "router": runtime.router_config,
        "run": lambda args: run_command.config_from_args(args, args.out)}

#: The file's own length, shorter (truth and commands cut), longer (the square wave goes on).
SCENARIOS = [scenario.load("sim1"), scenario.load("sim2"), scenario.load("sim2", 25.0),
             scenario.load("sim1", 12.3), scenario.load("sim2", 150.0),
             scenario.load(REPO / "pac/core/scenarios/sim1.toml", 20.0)]


def read_back(argv: list[str] | tuple[str, ...]) -> Any:
    """The config ``pac`` builds from a command line (after ``python -m pac.cli``)."""
    args = PARSER.parse_args(list(argv))
    return READ[args.command](args)


def rt(**kw: Any) -> Any:
    return settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow], **kw)


ids = st.from_regex(checks.ID_PATTERN, fullmatch=True)
ports = st.integers(1, 65535)
seconds = st.floats(0.001, 1e4, allow_nan=False, allow_infinity=False)


@st.composite
def loops(draw: st.DrawFn, *, secure: bool | None = None) -> LoopRef:
    """A loop as a command line can give it: endpoints listened on (and connected to), the
    security profile's directory or none."""
    use_secure = draw(st.booleans()) if secure is None else secure
    proto = "tls" if use_secure else draw(st.sampled_from(["tcp", "udp"]))
    host = draw(st.sampled_from(["127.0.0.1", "10.231.0.2", "[::1]", "east.example"]))
    listen = tuple(f"{proto}/{host}:{p}" for p in draw(st.lists(ports, min_size=1, max_size=2)))
    connect = tuple(f"{proto}/{host}:{p}" for p in draw(st.lists(ports, max_size=3)))
    fusion_ids = draw(st.none() | st.lists(ids, min_size=1, max_size=3, unique=True).map(tuple))
    return LoopRef(
        scenario=draw(st.sampled_from(SCENARIOS)),
        run_id=draw(st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,20}", fullmatch=True)),
        vehicle=draw(ids),
        bus=BusConfig(listen=listen, connect=connect,
                      base_file=draw(st.none() | st.just("zenoh/base.json5"))),
        fusion_ids=fusion_ids,
        secure=Path("/etc/pac/certs") if use_secure else None,
        identity=draw(st.none() | ids) if use_secure else None)


# --------------------------------------------------------------------------- round trips


@rt()
@given(loop=loops(), seed=st.integers(0, 2**31), speed=st.none() | seconds,
       deadline=st.none() | seconds, forever=st.booleans(),
       record=st.none() | st.just(Path("out/run/plant_record.msgpack")),
       wait_workers=st.integers(0, 64), wait_fusion=st.integers(0, 4),
       wait_timeout=seconds)
def test_plant_config_round_trips(loop: LoopRef, seed: int, speed: float | None,
                                  deadline: float | None, forever: bool, record: Path | None,
                                  wait_workers: int, wait_fusion: int,
                                  wait_timeout: float) -> None:
    cfg = PlantConfig(loop=loop, seed=seed, speed=speed, deadline=deadline, forever=forever,
                      record=record, wait_workers=wait_workers, wait_fusion=wait_fusion,
                      wait_timeout=wait_timeout)
    argv = plant_command.argv(cfg)
    assert read_back(argv) == cfg, argv
    assert ("--lockstep" in argv) == cfg.lockstep


@rt()
@given(data=st.data(), spare=st.booleans())
def test_worker_config_round_trips(data: st.DataObject, spare: bool) -> None:
    loop = data.draw(loops(secure=False if spare else None))
    wid = None if spare else data.draw(st.sampled_from(loop.scenario.hypothesis_ids))
    stats = data.draw(st.none() | st.just(Path("out/logs/worker-j1.stats.json")))
    cfg = WorkerConfig(loop=loop, wid=wid, stats=stats)
    argv = worker_command.argv(cfg)
    assert read_back(argv) == cfg, argv
    assert ("--spare" in argv) == spare and ("--id" in argv) != spare


@rt()
@given(data=st.data(), J=st.floats(1e-3, 1e9), C=st.floats(1e-3, 1e9))
def test_worker_of_any_theta_round_trips(data: st.DataObject, J: float, C: float) -> None:
    """``--id m1 --theta J=…,C=…``: a hypothesis outside the grid (a moving bank's newcomer),
    its floats exactly; a spare's stdin line carries the same."""
    loop = data.draw(loops())
    wid = data.draw(ids)
    join_tick = data.draw(st.none() | st.integers(1, 10**6))
    theta = {"J": J, "C": C}
    cfg = WorkerConfig(loop=loop, wid=wid, theta=theta, join_tick=join_tick)
    argv = worker_command.argv(cfg)
    assert read_back(argv) == cfg, argv
    assert parse_spare_line(spare_line(wid, theta, join_tick)) == (wid, theta, join_tick,
                                                                    None, ())
    assert parse_spare_line(spare_line(wid)) == (wid, None, None, None, ())
    slot = data.draw(st.integers(0, 255))  # where keys name slots (docs/protocol.md §6.9)
    assert parse_spare_line(spare_line(wid, theta, join_tick, slot)) == (wid, theta,
                                                                          join_tick, slot, ())
    assert parse_spare_line(spare_line(wid, slot=slot)) == (wid, None, None, slot, ())


@rt()
@given(data=st.data())
def test_a_worker_of_several_hypotheses_round_trips(data: st.DataObject) -> None:
    """``--id j1 --id j3 ...``: one process hosting several hypotheses of the bank, in the
    order given; a spare's stdin line names them the same way."""
    loop = data.draw(loops(secure=False))
    wids = data.draw(st.lists(st.sampled_from(loop.scenario.hypothesis_ids), min_size=2,
                              unique=True))
    cfg = WorkerConfig(loop=loop, wid=wids[0], more=tuple(wids[1:]))
    argv = worker_command.argv(cfg)
    assert read_back(argv) == cfg and cfg.wids == tuple(wids), argv
    assert argv.count("--id") == len(wids)
    assert parse_spare_line(spare_line(wids[0], more=tuple(wids[1:]))) == (
        wids[0], None, None, None, tuple(wids[1:]))


@pytest.mark.parametrize("bad", ["J=1", "J=0,C=1", "J=1,C=inf", "J=1,J=2", "J=a,C=1", "",
                                 "J=1,C=2,b=3", "J=1,b=2", "1J=1,C=2"])
def test_a_malformed_theta_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="theta"):
        read_back(["worker", "--id", "m1", "--theta", bad, "sim1", "--run", "r1"])
    with pytest.raises(ValueError, match="--theta with --spare"):
        read_back(["worker", "--spare", "--theta", "J=1,C=1", "sim1", "--run", "r1"])


@rt()
@given(loop=loops(), fid=ids, speed=st.none() | st.floats(0.01, 100.0),
       below=st.none() | st.floats(0.01, 0.99), startup_wait=seconds)
def test_fusion_config_round_trips(loop: LoopRef, fid: str, speed: float | None,
                                   below: float | None, startup_wait: float) -> None:
    """``below``: the deadline as a fraction of the tick period (real time refuses one at or
    above it), or none."""
    period = loop.scenario.dt / (speed or 1.0)
    deadline = None if below is None else below * period
    cfg = FusionConfig(loop=loop, fid=fid, deadline=deadline, startup_wait=startup_wait,
                       speed=speed)
    argv = fusion_command.argv(cfg)
    assert read_back(argv) == cfg, argv


@rt()
@given(listen=st.lists(ports, min_size=1, max_size=2), connect=st.lists(ports, max_size=2),
       vehicle=ids, secure=st.booleans(), identity=st.none() | ids)
def test_router_config_round_trips(listen: list[int], connect: list[int], vehicle: str,
                                   secure: bool, identity: str | None) -> None:
    proto = "tls" if secure else "tcp"
    cfg = RouterConfig(runtime.Network(
        listen=tuple(f"{proto}/10.0.0.1:{p}" for p in listen),
        connect=tuple(f"{proto}/10.0.0.2:{p}" for p in connect),
        vehicle=vehicle, secure=Path("certs") if secure else None,
        identity=identity if secure else None))
    assert read_back(runtime.router_argv(cfg)) == cfg


@st.composite
def runs(draw: st.DrawFn) -> RunConfig:
    """A ``pac run`` as its command line can give it: any pace, deadlines (below the tick in
    real time), replicas, spares, faults on its processes, the security profile (on a tls
    endpoint, one hypothesis a worker process), outside workers, hypotheses per worker."""
    sc = draw(st.sampled_from(SCENARIOS))
    speed = draw(st.none() | st.floats(0.01, 100.0))
    period = sc.dt / (speed or 1.0)
    secure = draw(st.booleans())
    endpoint = f"{'tls' if secure else draw(st.sampled_from(['tcp', 'udp']))}/127.0.0.1:" \
               f"{draw(st.integers(1024, 65535))}"
    ids = sc.hypothesis_ids
    external = tuple(draw(st.lists(st.sampled_from(ids), max_size=2, unique=True)))
    per_worker = None if secure else draw(st.none() | st.integers(1, 4))
    fusion = draw(st.integers(1, 3))
    inside = [w for w in ids if w not in external]
    targets = ["plant", *[f"fusion-{chr(ord('a') + i)}" for i in range(fusion)],
               *([f"worker-{w}" for w in inside] if per_worker in (None, 1) else [])]
    last = (sc.steps - 1) * sc.dt
    faults = tuple(draw(st.lists(st.builds(
        Fault, st.sampled_from(targets), st.sampled_from(["kill", "stop", "cont", "term"]),
        st.floats(0.0, last)), max_size=3)))
    return RunConfig(
        scenario=sc, out=Path(draw(st.sampled_from(["out/run-sim1", "out/r 1", "/tmp/r"]))),
        seed=draw(st.integers(0, 2**31)), endpoint=endpoint, speed=speed, fusion=fusion,
        fusion_deadline=draw(st.none() | st.floats(0.01, 0.99).map(lambda b: b * period)),
        plant_deadline=draw(st.none() | seconds), spares=draw(st.integers(0, 3)),
        faults=faults, secure=Path("certs") if secure else None,
        hypotheses_per_worker=per_worker, external=external)


@rt()
@given(cfg=runs())
def test_run_config_round_trips(cfg: RunConfig) -> None:
    """``pac run``'s command line reads back as the run it was built from, but for what each
    run draws afresh: its run id and its ports."""
    argv = run_command.argv(cfg)
    back = read_back(argv)
    assert replace(back, run_id=cfg.run_id, ports=cfg.ports) == cfg, argv
    assert ("--lockstep" in argv) == cfg.lockstep


def test_a_run_reads_its_defaults_as_pac_run_documents_them() -> None:
    """No option: sim1 at the default pace on the default endpoint, out/run-<scenario>;
    --secure alone: the endpoint's tls twin; pac demo: sim2 at speed 4, out/demo."""
    plain = read_back(["run", "sim1"])
    assert (plain.speed, plain.endpoint, plain.out, plain.fusion, plain.spares) == (
        runtime.DEFAULT_SPEED, runtime.DEFAULT_ENDPOINT, Path("out/run-sim1"), 2, 1)
    assert read_back(["run", "sim1", "--secure", "c"]).endpoint == runtime.SECURE_DEFAULT_ENDPOINT
    args = PARSER.parse_args(["demo"])
    demo = run_command.config_from_args(args, args.out)
    assert (demo.scenario.name, demo.speed, demo.out) == ("sim2", 4.0, Path("out/demo"))


@rt()
@given(scenario_name=st.sampled_from(["sim1", "sim2"]), minutes=seconds, seed=st.integers(0, 99),
       kinds=st.lists(st.sampled_from(KINDS), min_size=1, unique=True).map(tuple),
       speed=st.floats(0.5, 10.0), fusion=st.integers(1, 3),
       deadlines=st.tuples(st.floats(0.01, 0.1), st.floats(0.2, 2.0)),
       stop_hold=st.tuples(st.floats(0.2, 1.0), st.floats(1.0, 2.0)),
       max_concurrent=st.integers(1, 4), port=ports)
def test_chaos_config_round_trips(scenario_name: str, minutes: float, seed: int,
                                  kinds: tuple[str, ...], speed: float, fusion: int,
                                  deadlines: tuple[float, float],
                                  stop_hold: tuple[float, float], max_concurrent: int,
                                  port: int) -> None:
    """The command a chaos report names (``ChaosConfig.command_line``) reads back as the
    chaos run it reports."""
    cfg = ChaosConfig(scenario=scenario_name, minutes=minutes, seed=seed, out=Path("out/c 1"),
                      kinds=kinds, speed=speed, fusion=fusion, fusion_deadline=deadlines[0],
                      plant_deadline=deadlines[1], stop_hold=stop_hold,
                      max_concurrent=max_concurrent, endpoint=f"tcp/127.0.0.1:{port}")
    argv = shlex.split(cfg.command_line())
    assert chaos_command.config_from_args(PARSER.parse_args(argv[1:])) == cfg, argv


def test_a_router_takes_no_option_of_the_loop() -> None:
    with pytest.raises(ValueError, match=r"fusion_ids = \('a',\), log_level = 'INFO'"):
        runtime.router_argv(RouterConfig(runtime.Network(fusion_ids=("a",))))


# --------------------------------------------------------------------------- options derived once


@dataclass(frozen=True)
class TidalPlantConfig(PlantConfig):
    """A plant config with one field more, written once: its option (flag, help, default,
    parsing) is its field's (pac.runtime.option)."""

    tide_m: float = runtime.option(1.5, "the tide a test adds (default %(default)s)",
                                   metavar="METRES", parse=runtime.positive_float)


def test_a_field_added_to_a_config_is_on_its_command_line_and_round_trips() -> None:
    """The new field is in the role's help with its default, left out of a command line at
    its default, written when set, and read back: argv -> config == config."""
    p = argparse.ArgumentParser()
    runtime.add_role_arguments(p, TidalPlantConfig)
    assert "--tide-m METRES" in p.format_help()
    assert "the tide a test adds (default 1.5)" in " ".join(p.format_help().split())
    loop = LoopRef(SCENARIOS[1], "r1", bus=BusConfig(listen=("tcp/127.0.0.1:7000",)))
    for cfg in (TidalPlantConfig(loop), TidalPlantConfig(loop, seed=3, tide_m=0.25)):
        argv = runtime.role_argv("plant", cfg)
        assert ("--tide-m" in argv) == (cfg.tide_m != 1.5), argv
        args = p.parse_args(argv[1:])
        assert TidalPlantConfig(loop=runtime.loop_ref(args),
                                **runtime.read_options(args, TidalPlantConfig)) == cfg
    with pytest.raises(SystemExit):  # the option's parse: a usage error, as for any option
        p.parse_args(["sim1", "--run", "r1", "--tide-m", "0"])


NETWORK = (runtime.Network, ())


@pytest.mark.parametrize(("command", "configs"), [
    ("plant", [(PlantConfig, ()), (PlantOutputs, ()), NETWORK]),
    ("fusion", [(FusionConfig, ()), NETWORK]),
    ("worker", [(WorkerConfig, ()), NETWORK]), ("run", [(RunConfig, ())]),
    ("demo", [(RunConfig, demo_command.SKIPPED)]), ("chaos", [(ChaosConfig, ())]),
    ("router", [NETWORK]),
    ("monitor", [(MonitorConfig, ()), NETWORK]), ("record", [(RecordConfig, ()), NETWORK]),
    ("foxglove", [(FoxgloveConfig, ()), NETWORK])])
def test_every_option_of_a_config_is_in_its_command_s_help(
        command: str, configs: list[tuple[type, tuple[str, ...]]]) -> None:
    """`pac COMMAND --help` lists each field's option with the field's help, for every command
    that starts or joins a loop: the options are the configs' fields (the role's, the run's,
    the network's), not a list kept beside them; pac demo leaves out the run's fields it
    names."""
    p = PARSER._subparsers._group_actions[0].choices[command]  # type: ignore[union-attr]
    text = " ".join(p.format_help().split())
    for cls, skipped in configs:
        for f, opt in runtime.options(cls):
            if opt.kind == "command":
                continue
            flags = {"pace": ["--lockstep", "--speed"], "scenario": ["SCENARIO", "--duration"]
                     }.get(opt.kind, [opt.metavar if opt.positional else
                                      opt.flag or "--" + f.name.replace("_", "-")])
            shown = all(flag in text for flag in flags)
            assert shown != (f.name in skipped), (command, f.name, flags)
            first_clause = " ".join(re.split(r"[(;]", opt.help)[0].split())
            assert (first_clause in text) == shown, (command, f.name)


@pytest.mark.parametrize(("command", "cls", "argv", "given"), [
    ("monitor", MonitorConfig,
     ["--run", "r1", "--duration", "5", "--plain", "--scenario", "sim2", "--refresh", "2"],
     {"run": "r1", "duration": 5.0, "plain": True, "scenario": "sim2", "refresh_hz": 2.0}),
    ("record", RecordConfig,
     ["--out", "x.mcap", "--duration", "5", "--scenario", "sim2", "--no-liveliness", "--run",
      "r1"],
     {"out": Path("x.mcap"), "duration": 5.0, "scenario": "sim2", "liveliness": False,
      "run": "r1"}),
    ("foxglove", FoxgloveConfig,
     ["--host", "0.0.0.0", "--port", "0", "--run", "r1", "--scenario", "sim2", "--duration",
      "5"],
     {"host": "0.0.0.0", "port": 0, "run": "r1", "scenario": "sim2", "duration": 5.0})])
def test_an_observer_reads_its_options_as_its_config_s_fields(
        command: str, cls: type, argv: list[str], given: dict[str, Any]) -> None:
    """`pac monitor`, `pac record` and `pac foxglove` read each option into its config's
    field, and an option left out as the field's default; a bad value is a usage error."""
    p = PARSER._subparsers._group_actions[0].choices[command]  # type: ignore[union-attr]
    assert runtime.read_options(p.parse_args(argv), cls) == given
    required = argv[:2] if command == "record" else []
    defaults = {f.name: f.default for f, _ in runtime.options(cls) if f.name != "out"}
    assert runtime.read_options(p.parse_args(required), cls) == (
        defaults | ({"out": Path("x.mcap")} if required else {}))
    with pytest.raises(SystemExit):
        p.parse_args([*required, "--duration", "0"])


# --------------------------------------------------------------------------- what cannot be said


def test_what_a_command_line_cannot_carry_is_refused() -> None:
    loop = LoopRef(SCENARIOS[0], "r1", bus=BusConfig(listen=("tcp/127.0.0.1:0",)))
    with pytest.raises(ValueError, match=r"commands_per_s = 5\.0: .*no option"):
        plant_command.argv(PlantConfig(loop, commands_per_s=5.0))
    with pytest.raises(ValueError, match=r"handoff_timeout"):
        worker_command.argv(WorkerConfig(loop, "j1", handoff_timeout=1.0))
    with pytest.raises(ValueError, match=r"state_queries_per_s"):
        fusion_command.argv(FusionConfig(loop, "a", state_queries_per_s=1.0))
    with pytest.raises(ValueError, match=r"only its endpoints"):  # a lease has no option
        lease = msgspec.structs.replace(loop.bus, lease_ms=500)
        worker_command.argv(WorkerConfig(replace(loop, bus=lease), "j1"))
    with pytest.raises(ValueError, match=r"only its endpoints"):  # it would listen ephemeral
        worker_command.argv(WorkerConfig(replace(loop, bus=BusConfig(
            connect=("tcp/127.0.0.1:7447",))), "j1"))
    with pytest.raises(ValueError, match=r"'sim1' differs from its file 'sim1'"):
        worker_command.argv(WorkerConfig(replace(loop, scenario=replace(SCENARIOS[0],
                                                                        u_max=2.0)), "j1"))
    with pytest.raises(ValueError, match=r"spare worker with --secure"):
        WorkerConfig(replace(loop, secure=Path("certs")), None)


def test_the_worker_command_refuses_an_id_outside_the_bank() -> None:
    with pytest.raises(ValueError, match=r"--id 'j9': not a hypothesis of sim1 \(ids: j1, "):
        read_back(["worker", "--id", "j9", "sim1", "--run", "r1"])
    with pytest.raises(ValueError, match=r"--id 'j9': not a hypothesis of sim1 \(ids: j1, "):
        read_back(["worker", "--id", "j1", "--id", "j9", "sim1", "--run", "r1"])


def test_several_hypotheses_in_one_process_refuse_what_names_one() -> None:
    """A process of several hypotheses has no θ, join tick or slot of its own (a moving bank's
    newcomer is one), no id twice, and no certificate: the secure profile's identity names
    one hypothesis."""
    base = ["worker", "--id", "j1", "--id", "j2"]
    for extra, match in ((["--id", "j1"], r"ids \['j1', 'j2', 'j1'\]: a hypothesis twice"),
                         (["--theta", "J=1,C=2"], r"theta = \{'J': 1\.0, 'C': 2\.0\} with "
                                                  r"several ids"),
                         (["--join-tick", "3"], r"join_tick = 3 with several ids")):
        with pytest.raises(ValueError, match=match):
            read_back([*base, *extra, "sim1", "--run", "r1"])
    loop = LoopRef(SCENARIOS[0], "r1", bus=BusConfig(listen=("tcp/127.0.0.1:0",)))
    with pytest.raises(ValueError, match=r"ids \['j1', 'j2'\] with --secure"):
        WorkerConfig(replace(loop, secure=Path("certs")), "j1", more=("j2",))


# --------------------------------------------------------------------------- pac run, manifests


@pytest.mark.parametrize(("kw", "deadlines"), [
    ({"speed": None}, ((None, None), (2.0, 1.0))),
    ({"speed": 4.0}, ((None, None), (0.9 * 0.025, 0.5 * 0.025))),
    ({"speed": 2.0, "plant_deadline": 1.0, "fusion_deadline": 0.04}, ((1.0, 0.04), (1.0, 0.04))),
    ({"speed": None, "router": True, "spares": 2}, ((None, None), (2.0, 1.0))),
    ({"speed": None, "secure": Path("certs")}, ((None, None), (2.0, 1.0))),
], ids=["lockstep", "real-time", "paced", "router-spares", "secure"])
def test_pac_run_launches_what_it_configured(
        kw: dict[str, Any], deadlines: tuple[tuple[float | None, float | None], ...]) -> None:
    """Every child of a run reads back as the run's own role config; deadlines left to the
    services are not written (``given``) but apply (``applied``): the services' 2 s and 1 s in
    lockstep, half and 0.9 tick in real time."""
    (given_, applied) = deadlines
    cfg = RunConfig(scenario=SCENARIOS[2], out=Path("unused"), endpoint="tcp/127.0.0.1:7450",
                    **kw)
    specs = {s.name: read_back(s.argv[3:]) for s in process_specs(cfg, Path("rec.npz"))}
    plant = specs["plant"]
    assert plant == cfg.plant_config(Path("rec.npz"))
    assert (plant.deadline, specs["fusion-a"].deadline) == given_
    assert (plant.control_deadline, specs["fusion-b"].tick_deadline) == pytest.approx(applied)
    assert (cfg.plant_deadline_s, cfg.fusion_deadline_s) == pytest.approx(applied)
    def stats(name: str) -> Path:  # where each writes its refusals at exit (the summary's)
        return service_stats_path(Path("rec.npz").parent, name)

    for fid in cfg.fusion_ids:
        assert specs[f"fusion-{fid}"] == replace(cfg.fusion_config(fid),
                                                 stats=stats(f"fusion-{fid}"))
    for wid in cfg.scenario.hypothesis_ids:
        assert specs[f"worker-{wid}"] == WorkerConfig(cfg.loop(), wid, stats=stats(f"worker-{wid}"))
    spares = {k: v for k, v in specs.items() if k.startswith("spare-")}
    assert spares == ({} if "secure" in kw else {
        f"spare-{i}": WorkerConfig(cfg.loop(), None, stats=stats(f"spare-{i}"))
        for i in range(1, cfg.spares + 1)})
    if cfg.router:
        assert specs["router"].bus.listen == (cfg.endpoint,)
    assert plant.loop.scenario == SCENARIOS[2] and plant.loop.scenario.duration == 25.0


def test_pac_run_starts_k_hypotheses_per_worker_process() -> None:
    """``hypotheses_per_worker = 3`` over sim2's four hypotheses: processes of j1-j3 and of j4,
    named by their first and last ids, each reading back as the config of its hypotheses; a
    spare taking over a process is told all its ids; the default is one per process for a
    bank of 2 a core or fewer, about two processes per core above; the refusals name the field."""
    cfg = RunConfig(scenario=SCENARIOS[2], out=Path("unused"), endpoint="tcp/127.0.0.1:7450",
                    speed=None, hypotheses_per_worker=3)
    specs = {s.name: s for s in process_specs(cfg, Path("rec.npz"))}
    workers = {n: read_back(s.argv[3:]) for n, s in specs.items() if n.startswith("worker-")}
    stats = service_stats_path(Path("."), "worker-j1..j3")
    assert workers == {
        "worker-j1..j3": WorkerConfig(cfg.loop(), "j1", more=("j2", "j3"), stats=stats),
        "worker-j4": WorkerConfig(cfg.loop(), "j4", stats=stats.with_name("worker-j4.stats.json"))}
    assert specs["worker-j1..j3"].ident == "j1 j2 j3" and specs["worker-j4"].ident == "j4"
    assert RunConfig(scenario=SCENARIOS[2], out=Path("u"), endpoint="tcp/127.0.0.1:7450",
                     speed=None).per_worker == 1
    assert [worker_command.default_per_process(n, 2) for n in (4, 5, 8, 16, 17, 64, 128)] == [
        1, 2, 2, 4, 5, 16, 32]
    assert worker_command.default_per_process(64, 32) == 1
    with pytest.raises(ValueError, match=r"hypotheses_per_worker = 0: expected an int >= 1"):
        RunConfig(scenario=SCENARIOS[2], out=Path("u"), hypotheses_per_worker=0)
    with pytest.raises(ValueError, match=r"hypotheses_per_worker = 2 with secure"):
        RunConfig(scenario=SCENARIOS[2], out=Path("u"), hypotheses_per_worker=2,
                  secure=Path("certs"), endpoint="tls/127.0.0.1:7450")
    with pytest.raises(ValueError, match=r"no process 'worker-j1'"):  # j1 is in a group
        RunConfig(scenario=SCENARIOS[2], out=Path("u"), hypotheses_per_worker=2,
                  faults=(Fault.parse("worker-j1:kill@1"),))


def test_the_services_defaults_are_defined_once() -> None:
    """`pac plant`/`pac fusion`, manifests and `pac run` apply the services' default deadlines
    (docs/architecture.md §7)."""
    assert (plant_service.default_deadline(None), fusion_service.default_deadline(None)) == \
        (2.0, 1.0)
    assert (plant_service.default_deadline(0.1), fusion_service.default_deadline(0.1)) == \
        pytest.approx((0.09, 0.05))
    lockstep = RunConfig(scenario=SCENARIOS[0], out=Path("run"), speed=None)
    assert (lockstep.plant_deadline_s, lockstep.fusion_deadline_s) == (2.0, 1.0)
    args = PARSER.parse_args(["fusion", "--id", "a", "sim1", "--run", "r", "--speed", "4"])
    assert fusion_command.config(args).tick_deadline == pytest.approx(0.0125)


def test_the_plant_and_fusion_read_the_pace_alike() -> None:
    """`pac plant` and `pac fusion` with the same pace options (none, --lockstep, --speed 4)
    run at the same pace, the default being `pac run`'s and a manifest's (real time, 1 × dt)."""
    loop = ["sim1", "--run", "r"]
    for pace, speed in (([], runtime.DEFAULT_SPEED), (["--lockstep"], None),
                        (["--speed", "4"], 4.0)):
        plant = read_back(["plant", *loop, *pace])
        fusion = read_back(["fusion", "--id", "a", *loop, *pace])
        assert plant.speed == fusion.speed == speed, pace
    assert PARSER.parse_args(["run", "sim1"]).speed == runtime.DEFAULT_SPEED
    assert manifest.ScenarioSection("sim1", "r").speed == runtime.DEFAULT_SPEED


@pytest.mark.parametrize("example", ["netns.toml", "local.toml"])
def test_a_manifest_launches_what_it_says(example: str) -> None:
    m = manifest.load(REPO / "deploy" / "examples" / example)
    sc = m.scenario
    for host in m.host_names:
        for spec in m.processes_for(host):
            cfg = read_back(spec.argv[3:])
            if isinstance(cfg, RouterConfig):
                continue
            loop = cfg.loop
            assert (loop.run_id, loop.vehicle, loop.fusion_ids) == (
                sc.run_id, sc.vehicle, tuple(m.fusion_ids))
            assert loop.scenario == m.loop_scenario
            if isinstance(cfg, PlantConfig):
                assert (cfg.seed, cfg.speed, cfg.forever, cfg.control_deadline) == (
                    sc.seed, sc.speed, True, pytest.approx(0.9 * 0.1 / sc.speed))
            elif isinstance(cfg, FusionConfig):
                assert cfg.tick_deadline == pytest.approx(sc.deadline or 0.5 * 0.1 / sc.speed)


def test_a_router_with_no_listen_endpoint_listens_on_the_default() -> None:
    cfg = read_back(["router"])
    assert cfg == RouterConfig() and cfg.bus == BusConfig(mode="router",
                                                          listen=(runtime.DEFAULT_ENDPOINT,))


def test_the_duration_is_given_only_when_it_is_not_the_files() -> None:
    sc = scenario.load("sim2")
    assert runtime.scenario_argv(sc) == ["sim2"]
    assert runtime.scenario_argv(sc.with_duration(30.0)) == ["sim2", "--duration", "30.0"]


@pytest.mark.parametrize(("argv", "token_id"), [
    (["monitor"], f"monitor-{os.getpid()}"),
    (["monitor", "--secure", "certs"], "observer"),
    (["monitor", "--secure", "certs", "--identity", "operator"], "operator"),
], ids=["plain", "secure", "secure-identity"])  # ids without the pid: xdist workers agree
def test_an_observer_token_id_is_its_identity_in_the_secure_profile(argv: list[str],
                                                                     token_id: str) -> None:
    """The access control lets an identity declare its own token only (pac/bus/security.py):
    with --secure an observer's token id is its identity; else ``<name>-<pid>``."""
    net = runtime.network(PARSER.parse_args(argv))
    assert runtime.observer_token_id(net, "monitor") == token_id
