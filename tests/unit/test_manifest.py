"""pac.deploy.manifest (launch manifests) and ``pac launch --dry-run``: no process runs; a
real ``pac launch`` is tests/system/test_launch.py.

The reference layout is docs/architecture.md §7 "Across machines": host plant 10.231.0.1 (plant,
fusion a),
west 10.231.0.2 (workers j1 j2, fusion b), east 10.231.0.3 (workers j3 j4), port 7447 each;
the hub (a ``pac router``) on the plant's host's 7447, the plant on 7448, fusion a on 7449,
fusion b on west's 7448 (pac.deploy.manifest, "Links and endpoints").
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import DELETE, merged

from pac import wire
from pac.cli import launch
from pac.cli import plant as plant_cli
from pac.cli.args import CliError
from pac.core import structs
from pac.deploy import manifest
from pac.deploy.manifest import Endpoint, Manifest, ManifestError
from pac.fusion import command as fusion_command
from pac.fusion import service as fusion_service

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "deploy" / "examples"

#: The netns.toml layout as a mapping, for one-field mutations.
BASE: dict[str, Any] = {
    "scenario": {"name": "sim2", "run": "t1"},
    "hosts": {
        "plant": {"address": "10.231.0.1", "listen": "tcp/10.231.0.1:7447", "plant": True,
                  "fusion": ["a"]},
        "west": {"address": "10.231.0.2", "listen": "tcp/10.231.0.2:7447",
                 "workers": ["j1", "j2"], "fusion": ["b"]},
        "east": {"address": "10.231.0.3", "listen": "tcp/10.231.0.3:7447",
                 "workers": ["j3", "j4"]},
    },
}


def build(overrides: dict[str, Any] | None = None) -> Manifest:
    return manifest.from_dict(merged(BASE, overrides or {}), base_dir=REPO)


def flag_values(argv: tuple[str, ...], flag: str) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == flag]


# --------------------------------------------------------------------------- examples


def test_netns_example_is_the_reference_layout() -> None:
    m = manifest.load(EXAMPLES / "netns.toml")
    assert m.host_names == ["plant", "west", "east"]
    assert [h.address for h in m.hosts] == ["10.231.0.1", "10.231.0.2", "10.231.0.3"]
    assert [str(h.endpoint) for h in m.hosts] == [
        "tcp/10.231.0.1:7447", "tcp/10.231.0.2:7447", "tcp/10.231.0.3:7447"]
    assert m.scenario.name == "sim2" and m.scenario.mode == "realtime"
    assert m.hypothesis_ids == ("j1", "j2", "j3", "j4")
    names = {h: [s.name for s in m.processes_for(h)] for h in m.host_names}
    assert names == {"plant": ["router", "plant", "fusion-a"],
                     # first half of the bank, and a spare worker on each host with workers
                     "west": ["fusion-b", "worker-j1", "worker-j2", "spare-1"],
                     "east": ["worker-j3", "worker-j4", "spare-1"]}
    assert m.security is None
    east = {s.name: s for s in m.processes_for("east")}
    assert (east["worker-j3"].group, east["worker-j3"].ident) == ("worker", "j3")
    spare = east["spare-1"]
    assert spare.spare and spare.group == "worker" and "--spare" in spare.argv
    assert "--id" not in spare.argv and "--listen" not in spare.argv  # it only dials


def test_local_example_is_three_hosts_on_loopback() -> None:
    m = manifest.load(EXAMPLES / "local.toml")
    assert [str(h.endpoint) for h in m.hosts] == [
        "tcp/127.0.0.1:7447", "tcp/127.0.0.1:7450", "tcp/127.0.0.1:7452"]
    assert [str(e) for e in (m.plant_endpoint, *m.fusion_endpoints)] == [
        "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449", "tcp/127.0.0.1:7451"]
    roles = [[s.name for s in m.processes_for(h)] for h in m.host_names]
    assert roles == [["router", "plant", "fusion-a"],
                     ["fusion-b", "worker-j1", "worker-j2", "spare-1"],
                     ["worker-j3", "worker-j4", "spare-1"]]


# --------------------------------------------------------------------------- command lines


def test_plant_host_command_lines() -> None:
    m = manifest.load(EXAMPLES / "netns.toml")
    router, plant, fusion = m.processes_for("plant", pac=("pac",))
    assert router.argv == ("pac", "router", "--no-gossip", "--listen", "tcp/10.231.0.1:7447")
    assert plant.argv == (
        "pac", "plant", "sim2", "--run", "netns", "--vehicle", "auv0", "--fusion-ids", "a,b",
        "--seed", "0",
        "--speed", "1.0", "--forever", "--wait-workers", "4", "--wait-fusion", "2",
        "--no-gossip", "--listen", "tcp/10.231.0.1:7448", "--connect", "tcp/10.231.0.1:7447")
    assert fusion.argv == (
        "pac", "fusion", "--id", "a", "sim2", "--run", "netns", "--vehicle", "auv0",
        "--fusion-ids", "a,b", "--speed", "1.0", "--no-gossip",
        "--listen", "tcp/10.231.0.1:7449",
        "--connect", "tcp/10.231.0.1:7447", "--connect", "tcp/10.231.0.1:7448")
    assert router.restart and plant.restart and fusion.restart
    assert plant.env == {"PYTHONUNBUFFERED": "1"}


def test_worker_command_lines_and_default_interpreter() -> None:
    m = manifest.load(EXAMPLES / "netns.toml")
    j3, j4, spare = m.processes_for("east")
    assert j3.argv[:3] == (sys.executable, "-m", "pac.cli")  # no console script needed
    assert j3.argv[3:] == (
        "worker", "--id", "j3", "sim2", "--run", "netns", "--vehicle", "auv0",
        "--fusion-ids", "a,b", "--no-gossip",
        "--connect", "tcp/10.231.0.1:7448", "--connect", "tcp/10.231.0.1:7449",
        "--connect", "tcp/10.231.0.2:7448", "--connect", "tcp/10.231.0.1:7447")
    assert j4.argv[6:] == j3.argv[6:]
    assert spare.argv[3:9] == ("worker", "--spare", "sim2", "--run", "netns", "--vehicle")
    assert flag_values(spare.argv, "--connect") == flag_values(j4.argv, "--connect")


def test_a_host_may_run_several_hypotheses_per_worker_process() -> None:
    """``hypotheses_per_worker = 2``: west's j1 and j2 in one process, named by its first and
    last ids, whose command line names both (``--id`` each), on a worker's links; its spare is
    told both ids; east keeps the default, one each for a bank this small."""
    m = build({"hosts": {"west": {"hypotheses_per_worker": 2}}})
    group, spare = m.processes_for("west")[1:]
    assert group.name == "worker-j1..j2" and flag_values(group.argv, "--id") == ["j1", "j2"]
    assert group.ident == "j1 j2" and group.group == "worker" and spare.spare
    assert flag_values(group.argv, "--connect") == flag_values(spare.argv, "--connect")
    assert [p.name for p in m.processes_for("east")] == ["worker-j3", "worker-j4", "spare-1"]


@pytest.mark.parametrize("example", ["netns.toml", "local.toml"])
def test_links_are_explicit_and_linear_in_the_bank(example: str) -> None:
    """docs/architecture.md §7 "Topology": gossip off everywhere; the hub, the plant and each
    replica listen on fixed endpoints of their own; a worker dials the plant, every replica
    and the hub and listens nowhere; a replica dials the hub, the plant and the replicas
    before it; the plant the hub; the hub nothing. Every dialled endpoint is listened on."""
    m = manifest.load(EXAMPLES / example)
    specs = [s for h in m.host_names for s in m.processes_for(h)]
    assert all("--no-gossip" in s.argv for s in specs)
    listen = {s.name: flag_values(s.argv, "--listen") for s in specs}
    connect = {s.name: flag_values(s.argv, "--connect") for s in specs}
    hub, plant = str(m.hub.endpoint), str(m.plant_endpoint)
    fusions = [str(e) for e in m.fusion_endpoints]
    assert listen["router"] == [hub] and connect["router"] == []
    assert listen["plant"] == [plant] and connect["plant"] == [hub]
    for i, fid in enumerate(m.fusion_ids):
        assert listen[f"fusion-{fid}"] == [fusions[i]]
        assert connect[f"fusion-{fid}"] == [hub, plant, *fusions[:i]]
    workers = [s for s in specs if s.group == "worker"]
    assert all(listen[s.name] == [] and connect[s.name] == [plant, *fusions, hub]
               for s in workers)
    listened = [ep for eps in listen.values() for ep in eps]
    assert len(set(listened)) == len(listened) == 2 + len(fusions)
    assert {ep for eps in connect.values() for ep in eps} == set(listened) - {hub} | {hub}
    # every hypothesis runs exactly once, every fusion id once
    names = [s.name for s in specs]
    assert sorted(n for n in names if n.startswith("worker-")) == [
        f"worker-j{i}" for i in range(1, 5)]
    assert names.count("plant") == 1


def test_the_hub_is_where_router_is_set_else_on_the_plants_host() -> None:
    m = build({"hosts": {"east": {"router": True}}})
    assert m.hub.name == "east" and [h.router for h in m.hosts] == [False, False, True]
    router, j3, *_ = m.processes_for("east", pac=("pac",))
    assert router.argv == ("pac", "router", "--no-gossip", "--listen", "tcp/10.231.0.3:7447")
    assert flag_values(j3.argv, "--connect")[-1] == "tcp/10.231.0.3:7447"
    assert "router" not in [s.name for s in m.processes_for("plant")]
    assert build().hub.name == "plant"


def test_declared_ports_are_where_the_plant_and_replicas_listen() -> None:
    m = build({"hosts": {"plant": {"ports": [9001, 9002]}, "west": {"ports": [9003]}}})
    assert [str(e) for e in (m.plant_endpoint, *m.fusion_endpoints)] == [
        "tcp/10.231.0.1:9001", "tcp/10.231.0.1:9002", "tcp/10.231.0.2:9003"]
    (_, plant, fusion_a) = m.processes_for("plant")
    assert flag_values(plant.argv, "--listen") == ["tcp/10.231.0.1:9001"]
    assert flag_values(fusion_a.argv, "--listen") == ["tcp/10.231.0.1:9002"]


def test_options_reach_the_command_lines() -> None:
    m = build({"scenario": {"seed": 7, "vehicle": "auv3", "speed": 4, "deadline": 0.01,
                            "duration": 30}})
    _, plant, fusion = m.processes_for("plant", pac=("pac",))
    assert flag_values(plant.argv, "--seed") == ["7"]
    assert flag_values(plant.argv, "--speed") == ["4.0"]
    assert flag_values(plant.argv, "--duration") == ["30.0"]
    assert flag_values(fusion.argv, "--deadline") == ["0.01"]
    assert flag_values(plant.argv, "--wait-timeout") == []  # the plant's default
    (_, slow, _) = build({"scenario": {"startup_timeout": 90}}).processes_for("plant")
    assert flag_values(slow.argv, "--wait-timeout") == ["90.0"]
    assert flag_values(fusion.argv, "--duration") == ["30.0"]
    assert all(flag_values(s.argv, "--vehicle") == ["auv3"]
               for h in m.host_names for s in m.processes_for(h))
    (lock,) = [s for s in build({"scenario": {"mode": "lockstep"}}).processes_for("plant")
               if s.name == "plant"]
    assert "--lockstep" in lock.argv and "--forever" not in lock.argv
    assert "--speed" not in lock.argv


def test_a_lockstep_manifest_gives_its_plant_a_run_directory() -> None:
    """``[scenario] out``: the plant of a lockstep manifest writes runs.npz and summary.json
    there at the end (``pac plant --out``, docs/outputs.md), the path relative to the
    manifest's folder; a realtime plant runs on past the scenario, so it is refused there."""
    m = build({"scenario": {"mode": "lockstep", "out": "runs/t1"}})
    (plant,) = [s for s in m.processes_for("plant") if s.name == "plant"]
    assert flag_values(plant.argv, "--out") == [str(REPO / "runs" / "t1")]
    parsed = argparse.ArgumentParser()
    plant_cli.add_arguments(parsed)
    assert parsed.parse_args(plant.argv[4:]).out == REPO / "runs" / "t1"
    (plain,) = [s for s in build({"scenario": {"mode": "lockstep"}}).processes_for("plant")
                if s.name == "plant"]
    assert "--out" not in plain.argv
    with pytest.raises(ManifestError, match=r"scenario\.out.*lockstep"):
        build({"scenario": {"out": "runs/t1"}})


def test_fusion_deadline_defaults_to_the_services_half_a_tick_in_realtime() -> None:
    """Real time: fusion's deadline must be below the tick period dt / speed (sim2: dt = 0.1 s);
    without one the replica takes the fusion service's default, half of it (as under `pac
    run`); lockstep has no period, so no check and the service's lockstep default. Read as the
    launched replica reads its command line (pac.fusion.command)."""
    def fusion_deadline(**scenario: Any) -> float:
        (fusion,) = [s for s in build({"scenario": scenario}).processes_for("plant")
                     if s.name == "fusion-a"]
        p = argparse.ArgumentParser()
        fusion_command.add_arguments(p)
        return fusion_command.config(p.parse_args(fusion.argv[4:])).tick_deadline

    assert fusion_deadline() == 0.05
    assert fusion_deadline(speed=4) == 0.0125
    assert fusion_deadline(mode="lockstep") == fusion_service.LOCKSTEP_REPORTS_DEADLINE
    assert fusion_deadline(mode="lockstep", deadline=2.0) == 2.0
    assert fusion_deadline(deadline=0.03) == 0.03


def test_scenario_and_security_paths_are_relative_to_the_manifest(
        tmp_path: Path, write_scenario: Any) -> None:
    write_scenario(name="mine.toml")
    text = (EXAMPLES / "local.toml").read_text().replace('name = "sim2"', 'name = "mine.toml"')
    (tmp_path / "m.toml").write_text(text + '\n[security]\ndir = "certs"\n')
    m = manifest.load(tmp_path / "m.toml")
    assert m.scenario.name == str(tmp_path / "mine.toml")
    assert m.security is not None and m.security.dir == tmp_path / "certs"
    (_, plant, _) = m.processes_for("plant")
    assert plant.argv[4] == str(tmp_path / "mine.toml")


def test_a_secure_moving_bank_names_each_worker_by_its_slot() -> None:
    """A moving bank with [security] (docs/security.md §12): worker i runs with ``--slot i``
    (certificate ``worker-s<i>``), each worker host keeps a spare, told the slot with the id,
    and a newcomer holds the slot it takes; the same manifest without [security] names no
    slot, and a fixed bank with [security] still has no spares."""
    tls = {h: {"listen": BASE["hosts"][h]["listen"].replace("tcp/", "tls/")}
           for h in BASE["hosts"]}
    m = build({"scenario": {"name": "sim3"}, "security": {"dir": "certs"}, "hosts": tls})
    assert m.slot_keys
    west = {s.name: s for s in m.processes_for("west")}
    assert flag_values(west["worker-j2"].argv, "--slot") == ["1"]
    assert west["worker-j2"].ident == "j2 s=1" and "spare-1" in west
    spec = m.newcomer_spec("east", wire.BankSlot(id="m1", theta={"J": 1422.2, "C": 150.0}), 17, 3)
    assert flag_values(spec.argv, "--slot") == ["3"] and flag_values(spec.argv, "--secure")
    assert spec.ident == "m1 J=1422.2 C=150.0 k=17 s=3"
    plain = build({"scenario": {"name": "sim3"}})
    assert not plain.slot_keys and not flag_values(
        plain.processes_for("west")[1].argv, "--slot")
    fixed = build({"security": {"dir": "certs"}, "hosts": tls})
    assert not [s for s in fixed.processes_for("west") if s.spare]


def test_default_listen_endpoint_and_ipv6() -> None:
    m = build({"hosts": {"east": {"listen": DELETE}}})
    assert str(m.host("east").listen) == "tcp/10.231.0.3:7447"
    m6 = build({"hosts": {"east": {"address": "fd00::3", "listen": "tcp/[fd00::3]:7447"}}})
    assert str(m6.host("east").endpoint) == "tcp/[fd00::3]:7447"
    assert Endpoint.parse("udp/10.0.0.1:7000", "x") == Endpoint("udp", "10.0.0.1", 7000)


def test_wildcard_listen_is_reached_at_the_address() -> None:
    m = build({"hosts": {"west": {"listen": "tcp/0.0.0.0:7447"}}})
    fusion_b, j1, *_ = m.processes_for("west")
    assert flag_values(fusion_b.argv, "--listen") == ["tcp/0.0.0.0:7448"]
    assert "tcp/10.231.0.2:7448" in flag_values(j1.argv, "--connect")


def test_an_external_hypothesis_runs_on_no_host_and_is_waited_for() -> None:
    """``external = ["j4"]`` (docs/worker.md): no host starts j4, the plant waits for 4."""
    m = build({"external": ["j4"], "hosts": {"east": {"workers": ["j3"]}}})
    assert m.external == ("j4",)
    names = [p.name for host in m.host_names for p in m.processes_for(host)]
    assert "worker-j4" not in names and "worker-j3" in names
    (_, plant, _) = m.processes_for("plant")
    assert flag_values(plant.argv, "--wait-workers") == ["4"]


# --------------------------------------------------------------------------- validation

BAD: list[tuple[str, dict[str, Any], str]] = [
    ("unknown top-level key", {"extra": {}}, r"unknown key 'extra'"),
    ("unknown scenario key", {"scenario": {"colour": 1}}, r"'scenario\.colour'"),
    ("unknown host key", {"hosts": {"west": {"gpu": True}}}, r"'hosts\.west\.gpu'"),
    ("unknown security key", {"security": {"dir": "c", "mode": "x"}}, r"'security\.mode'"),
    ("no scenario", {"scenario": DELETE}, r"\[scenario\]"),
    ("no hosts", {"hosts": DELETE}, r"\[hosts\]"),
    ("no plant", {"hosts": {"plant": {"plant": False}}}, r"no plant"),
    ("two plants", {"hosts": {"west": {"plant": True}}},
     r"hosts\.plant\.plant and hosts\.west\.plant"),
    ("fusion twice", {"hosts": {"west": {"fusion": ["a"]}}},
     r"hosts\.west\.fusion: fusion id 'a' is placed twice \(also in hosts\.plant\.fusion\)"),
    ("fusion twice on a host", {"hosts": {"plant": {"fusion": ["a", "a"]}}},
     r"hosts\.plant\.fusion: 'a' is placed twice"),
    ("no fusion", {"hosts": {"plant": {"fusion": []}, "west": {"fusion": []}}},
     r"no fusion replica"),
    ("hypothesis twice", {"hosts": {"east": {"workers": ["j2", "j3", "j4"]}}},
     r"hosts\.east\.workers: hypothesis 'j2' is placed twice \(also in hosts\.west\.workers\)"),
    ("hypothesis nowhere", {"hosts": {"east": {"workers": ["j3"]}}},
     r"hypothesis 'j4' of scenario sim2 is placed on no host"),
    ("unknown hypothesis", {"hosts": {"east": {"workers": ["j3", "j4", "j9"]}}},
     r"hosts\.east\.workers: 'j9' is not a hypothesis of scenario sim2"),
    ("unknown external", {"external": ["j9"]},
     r"external: 'j9' is not a hypothesis of scenario sim2 \(j1, j2, j3, j4\)"),
    ("external and placed", {"external": ["j2"]},
     r"external: hypothesis 'j2' is placed twice \(also in hosts\.west\.workers\)"),
    ("external twice", {"external": ["j4", "j4"], "hosts": {"east": {"workers": ["j3"]}}},
     r"external: 'j4' is placed twice"),
    ("bad protocol", {"hosts": {"west": {"listen": "quic/10.231.0.2:7447"}}},
     r"'hosts\.west\.listen' = 'quic/10\.231\.0\.2:7447': protocol 'quic'"),
    ("port too large", {"hosts": {"west": {"listen": "tcp/10.231.0.2:70000"}}},
     r"'hosts\.west\.listen' .*port 70000 is not in 1-65535"),
    ("port zero", {"hosts": {"west": {"listen": "tcp/10.231.0.2:0"}}},
     r"'hosts\.west\.listen' .*port 0 is not in 1-65535"),
    ("no protocol", {"hosts": {"west": {"listen": "10.231.0.2:7447"}}},
     r"'hosts\.west\.listen' = '10\.231\.0\.2:7447': must be PROTOCOL/HOST:PORT"),
    ("no port", {"hosts": {"west": {"listen": "tcp/10.231.0.2"}}}, r"hosts\.west\.listen"),
    ("listen elsewhere", {"hosts": {"west": {"listen": "tcp/10.9.9.9:7447"}}},
     r"'hosts\.west\.listen' = 'tcp/10\.9\.9\.9:7447': its host must be the host's address"),
    ("same endpoint", {"hosts": {"east": {"address": "10.231.0.2",
                                          "listen": "tcp/10.231.0.2:7447"}}},
     r"hosts\.east\.listen: endpoint tcp/10\.231\.0\.2:7447 is already hosts\.west's"),
    ("two hubs", {"hosts": {"west": {"router": True}, "east": {"router": True}}},
     r"two hubs: hosts\.west\.router and hosts\.east\.router"),
    ("ports too few", {"hosts": {"plant": {"ports": [7448]}}},
     r"'hosts\.plant\.ports' = \[7448\]: must be a list of 2 ports"),
    ("port out of range", {"hosts": {"west": {"ports": [0]}}}, r"'hosts\.west\.ports\[0\]' = 0"),
    ("port on the hub", {"hosts": {"plant": {"ports": [7447, 7449]}}},
     r"hosts\.plant\.ports: plant on tcp/10\.231\.0\.1:7447 collides with hosts\.plant\.listen"),
    ("ports collide", {"hosts": {"plant": {"ports": [7448, 7448]}}},
     r"hosts\.plant\.ports: fusion-a on tcp/10\.231\.0\.1:7448 collides with hosts\.plant's plant"),
    ("no address", {"hosts": {"east": {"address": DELETE}}}, r"'hosts\.east\.address'"),
    ("bad address", {"hosts": {"east": {"address": "10.231.0.999"}}},
     r"'hosts\.east\.address' = '10\.231\.0\.999'"),
    ("empty host", {"hosts": {"north": {"address": "10.231.0.4"}}},
     r"\[hosts\.north\] runs no process"),
    ("bad host name", {"hosts": {"no/rth": {"address": "10.231.0.4", "router": True}}},
     r"host name 'no/rth'"),
    ("plant not bool", {"hosts": {"plant": {"plant": "yes"}}}, r"'hosts\.plant\.plant' = 'yes'"),
    ("workers not a list", {"hosts": {"west": {"workers": "j1"}}},
     r"'hosts\.west\.workers' = 'j1'"),
    ("bad fusion id", {"hosts": {"plant": {"fusion": ["a/b"]}}},
     r"'hosts\.plant\.fusion\[0\]' = 'a/b': must be an id"),
    ("missing run", {"scenario": {"run": DELETE}}, r"'scenario\.run'"),
    ("bad run", {"scenario": {"run": "a b"}}, r"'scenario\.run' = 'a b'"),
    ("unknown scenario", {"scenario": {"name": "sim9"}}, r"'scenario\.name' = 'sim9'"),
    ("missing scenario file", {"scenario": {"name": "nope.toml"}}, r"'scenario\.name' = .*nope"),
    ("negative seed", {"scenario": {"seed": -1}}, r"'scenario\.seed' = -1"),
    ("bool seed", {"scenario": {"seed": True}}, r"'scenario\.seed' = True"),
    ("bad mode", {"scenario": {"mode": "fast"}}, r"'scenario\.mode' = 'fast'"),
    ("zero speed", {"scenario": {"speed": 0}}, r"'scenario\.speed' = 0"),
    ("zero startup", {"scenario": {"startup_timeout": 0}}, r"'scenario\.startup_timeout' = 0"),
    ("speed in lockstep", {"scenario": {"mode": "lockstep", "speed": 2.0}},
     r"'scenario\.speed' = 2\.0: only for mode"),
    ("bad deadline", {"scenario": {"deadline": "soon"}}, r"'scenario\.deadline' = 'soon'"),
    ("deadline at the tick", {"scenario": {"speed": 4, "deadline": 0.025}},
     r"'scenario\.deadline' = 0\.025: in real time it must be below the tick "
     r"period dt / speed = 0\.1 / 4 = 0\.025 s"),
    ("deadline above the tick", {"scenario": {"deadline": 0.5}},
     r"'scenario\.deadline' = 0\.5: .* = 0\.1 s"),
    ("bad vehicle", {"scenario": {"vehicle": "auv/0"}}, r"'scenario\.vehicle' = 'auv/0'"),
    ("vehicle starting with -", {"scenario": {"vehicle": "-auv"}},
     r"'scenario\.vehicle' = '-auv': must be an id: .*starting with a letter or digit"),
    ("fusion id too long", {"hosts": {"plant": {"fusion": ["a" * 33]}}},
     r"'hosts\.plant\.fusion\[0\]' = 'a{33}': must be an id: 1-32"),
    ("zero per worker", {"hosts": {"west": {"hypotheses_per_worker": 0}}},
     r"'hosts\.west\.hypotheses_per_worker' = 0"),
    ("per worker, secure", {"security": {"dir": "certs"},
                            "hosts": {"west": {"hypotheses_per_worker": 2, "spares": 0},
                                      "east": {"spares": 0}}},
     r"hosts\.west\.hypotheses_per_worker = 2: one hypothesis per process with \[security\]"),
]


@pytest.mark.parametrize(("overrides", "match"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_validation_names_the_offending_entry(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(ManifestError, match=match):
        build(overrides)


def test_unknown_host_is_refused() -> None:
    m = build()
    with pytest.raises(ManifestError, match=r"unknown host 'north': .*plant, west, east"):
        m.processes_for("north")


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match=r"manifest file .*missing\.toml.* does not exist"):
        manifest.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\n")
    with pytest.raises(ManifestError, match=r"bad\.toml: not valid TOML"):
        manifest.load(bad)
    two = tmp_path / "two.toml"
    two.write_text((EXAMPLES / "netns.toml").read_text().replace(
        'workers = ["j3", "j4"]', 'workers = ["j3", "j4"]\nplant = true'))
    with pytest.raises(ManifestError, match=re.escape(f"{two}: two plants")):
        manifest.load(two)


# --------------------------------------------------------------------------- pac launch


def launch_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pac launch")
    launch.add_arguments(p)
    return p.parse_args(list(argv))


def test_launch_dry_run_prints_the_command_lines(capsys: pytest.CaptureFixture[str]) -> None:
    netns = EXAMPLES / "netns.toml"
    assert launch.run(launch_args(str(netns), "--host", "west", "--dry-run")) == 0
    lines = capsys.readouterr().out.splitlines()
    expected = manifest.load(netns).processes_for("west")
    assert lines == [shlex.join(s.argv) for s in expected]
    argvs = [shlex.split(line) for line in lines]
    assert [a[3:6] for a in argvs] == [["fusion", "--id", "b"], ["worker", "--id", "j1"],
                                       ["worker", "--id", "j2"], ["worker", "--spare", "sim2"]]


def test_launch_refuses_an_unknown_host_or_a_bad_manifest(tmp_path: Path) -> None:
    with pytest.raises(CliError, match="unknown host 'north'"):
        launch.run(launch_args(str(EXAMPLES / "netns.toml"), "--host", "north", "--dry-run"))
    with pytest.raises(CliError, match="does not exist"):
        launch.run(launch_args(str(tmp_path / "none.toml"), "--host", "plant"))


# --------------------------------------------------------------------------- docs/deploy.md


def test_docs_field_table_is_the_code_s() -> None:
    """docs/deploy.md §1 holds ``fields_markdown()`` verbatim: every field a manifest accepts
    (the typed tables msgspec converts the file into), with its default, rule and meaning."""
    doc = (REPO / "docs" / "deploy.md").read_text()
    assert manifest.fields_markdown() in doc, (
        "docs/deploy.md's manifest table is out of date: paste "
        "`python -c 'from pac.deploy import manifest; print(manifest.fields_markdown())'`")


#: Each table of a manifest, where a test sets its fields (west: a host of the base layout).
TABLES = [("scenario", manifest.ScenarioSection), ("hosts.west", manifest.HostTable),
          ("", manifest.ManifestFile), ("security", manifest.SecuritySection)]


def _wrong_type(rule: str) -> Any:
    """A value of the wrong type for a field of this rule."""
    for start, value in (("must be true or false", "yes"), ("must be an integer", 1.5),
                         ("must be a finite number", "soon"), ("must be one of", "nope"),
                         ("must be a list", "j1")):
        if rule.startswith(start):
            return value
    return 3  # a string, a path


@pytest.mark.parametrize(("table", "f"), [
    (t, f) for t, cls in TABLES for f in structs.fields(cls)
    if f.key not in ("scenario", "hosts", "security")], ids=lambda x: getattr(x, "key", x))
def test_a_field_s_rule_is_the_one_its_table_documents(table: str, f: Any) -> None:
    """A value of the wrong type for any field is refused naming the field, the value and the
    rule the docs' table prints for it (one rule, written once in the field's annotation)."""
    value = _wrong_type(f.rule)
    path = f"{table}.{f.key}" if table else f.key
    tree: dict[str, Any] = {f.key: value}
    for name in reversed(table.split(".") if table else []):
        tree = {name: tree}
    with pytest.raises(ManifestError) as err:
        build(tree)
    assert str(err.value) == f"'{path}' = {value!r}: {f.rule}"
    prefix = {"hosts.west": "hosts.<name>"}.get(table, table)
    (row,) = [r for r in manifest.fields_markdown().splitlines()
              if r.startswith(f"| `{prefix + '.' if prefix else ''}{f.key}` |")]
    assert f"| {f.rule.replace('|', chr(92) + '|')} |" in row


def test_a_number_outside_its_bounds_names_them() -> None:
    """Bounds as the table prints them: no infinity for a number, no float for an integer."""
    for key, value, rule in (("speed", float("inf"), "must be a finite number > 0"),
                             ("seed", -1, "must be an integer >= 0")):
        with pytest.raises(ManifestError, match=re.escape(f"'scenario.{key}' = {value!r}: "
                                                          f"{rule}")):
            build({"scenario": {key: value}})
