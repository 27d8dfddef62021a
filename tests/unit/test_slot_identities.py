"""A moving bank in the security profile: a worker's identity is its slot (docs/security.md
§12). References: the ACL table of pac/bus/security.py's docstring (``worker-<id>`` may put
only its own report and ready keys and declare only its own token), the slot key ids of
docs/protocol.md §6.9 (``s<index>``, the Bank's slot index) and the certificates `pac certs`
issues (pac/cli/certs.py)."""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path
from typing import Any

import pytest
from pki import certs_args

from pac import wire
from pac.bus import BusConfig, MemoryBus, MemoryNetwork, security
from pac.cli import certs as certs_command
from pac.cli.main import build_parser
from pac.core import scenario
from pac.runtime import LoopRef
from pac.workers import command as worker_command
from pac.workers.service import WorkerConfig, spare_line, spare_main

V = wire.DEFAULT_VEHICLE
SIM3 = scenario.load("sim3")  # a moving bank of j1 … j4


def ingress(acl: dict[str, Any], identity: str, message: str) -> set[str]:
    """The key expressions ``identity`` may send a peer as ``message``."""
    rules = {r["id"]: r for r in acl["rules"]}
    subject = next(s["id"] for s in acl["subjects"] if identity in s["cert_common_names"])
    return {ke for p in acl["policies"] if subject in p["subjects"] for rid in p["rules"]
            if "ingress" in rules[rid]["flows"] and message in rules[rid]["messages"]
            for ke in rules[rid]["key_exprs"]}


def test_slot_key_ids_are_the_bank_s_slot_indices() -> None:
    assert [wire.slot_key_id(i) for i in range(3)] == ["s0", "s1", "s2"]
    assert [wire.slot_index(x) for x in ("s0", "s12", "s01", "s-1", "s", "j1", "s1x")] == [
        0, 12, None, None, None, None, None]
    assert wire.worker_key_ids(SIM3.hypothesis_ids, True) == ["s0", "s1", "s2", "s3"]
    assert wire.worker_key_ids(SIM3.hypothesis_ids, False) == ["j1", "j2", "j3", "j4"]
    with pytest.raises(wire.WireError, match="slot"):
        wire.slot_key_id(-1)


def test_a_slot_certificate_may_publish_only_its_slot_s_keys_and_token() -> None:
    acl = security.access_control(security.mesh_identities(["s0", "s1"], ["a"]), V)
    p = f"pac/{V}"
    assert ingress(acl, "worker-s0", "put") == {f"{p}/worker/s0/report", f"{p}/ready/worker/s0"}
    assert ingress(acl, "worker-s0", "liveliness_token") == {f"{p}/alive/worker/s0"}
    assert ingress(acl, "worker-s1", "put") == {f"{p}/worker/s1/report", f"{p}/ready/worker/s1"}
    for message in ("declare_queryable", "reply", "delete"):
        assert ingress(acl, "worker-s0", message) == set()


def test_certs_of_a_moving_bank_are_one_per_slot(tmp_path: Path) -> None:
    idents, _ = certs_command.identities(certs_args("--out", str(tmp_path), "--scenario", "sim3"))
    assert idents == ["plant", "fusion-a", "fusion-b", "worker-s0", "worker-s1", "worker-s2",
                      "worker-s3", "observer", "router"]  # the hub is a router
    idents, _ = certs_command.identities(certs_args("--out", str(tmp_path), "--scenario", "sim1"))
    assert "worker-j1" in idents and "worker-s0" not in idents  # a fixed bank: per id


def test_a_worker_s_keys_and_identity_name_its_slot_only_where_the_bank_moves_securely(
        ) -> None:
    secure = LoopRef(SIM3, "r1", secure=Path("certs"),
                     bus=BusConfig(listen=("tls/127.0.0.1:7447",)))
    assert secure.slot_keys and not LoopRef(SIM3, "r1").slot_keys
    assert not LoopRef(scenario.load("sim1"), "r1", secure=Path("certs")).slot_keys
    newcomer = WorkerConfig(secure, "m1", theta={"J": 1422.2, "C": 150.0}, join_tick=17, slot=3)
    assert newcomer.key_id == "s3"  # the retired worker's slot, key and certificate
    argv = worker_command.argv(newcomer)
    assert argv[argv.index("--slot") + 1] == "3"
    assert worker_command.config(build_parser().parse_args(argv)) == newcomer
    assert WorkerConfig(LoopRef(SIM3, "r1"), "j1").key_id == "j1"
    with pytest.raises(ValueError, match=r"slot = None .* --slot"):
        WorkerConfig(secure, "j1")
    with pytest.raises(ValueError, match=r"slot = 0: only a moving bank in the security"):
        WorkerConfig(LoopRef(SIM3, "r1"), "j1", slot=0)
    with pytest.raises(ValueError, match=r"slot = 4: the bank has slots 0 to 3"):
        WorkerConfig(secure, "j1", slot=4)


def test_a_ready_names_the_slot_s_occupant() -> None:
    r = wire.Ready(run="r1", epoch=1, n=0, role=wire.ROLE_WORKER, id="s3", wid="m1", heard=())
    assert wire.decode_ready(r.encode(), role="worker", id="s3").wid == "m1"
    plain = wire.Ready(run="r1", epoch=1, n=0, role=wire.ROLE_WORKER, id="j1", heard=())
    assert b"wid" not in plain.encode()  # optional: omitted, the plain profile's bytes
    with pytest.raises(wire.WireError, match=r"Ready\.wid"):
        wire.Ready(run="r1", epoch=1, n=0, role=wire.ROLE_WORKER, id="s3", wid="m/1", heard=())


def test_a_spare_of_a_secure_moving_bank_opens_its_slot_s_session_once_told(
        tmp_path: Path) -> None:
    """The spare is ready (imports, offline sequences) with no session: its certificate is
    the slot's it will take, which only the supervisor's line names (``s=3``); then it opens
    the session as ``worker-s3`` and serves as m1."""
    security.issue(tmp_path, security.mesh_identities(["s0", "s1", "s2", "s3"], ["a", "b"]))
    loop = LoopRef(SIM3, "r1", secure=tmp_path, bus=BusConfig(listen=("tls/127.0.0.1:7447",)))
    net = MemoryNetwork()
    opened: list[BusConfig] = []
    session = threading.Event()

    def factory(cfg: BusConfig) -> MemoryBus:
        opened.append(cfg)
        session.set()
        return net.bus()

    stop, ready, lines = threading.Event(), threading.Event(), queue.SimpleQueue[str]()
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(spare_main(
        WorkerConfig(loop, None), stop, lines.get, ready.set, factory)), daemon=True)
    thread.start()
    try:
        assert ready.wait(30) and not opened  # ready, and no session yet
        lines.put(spare_line("m1", {"J": 1422.2, "C": 150.0}, 17, 3))
        assert session.wait(30)
        [cfg] = opened
        cert = json.loads(dict(cfg.insertions())["transport/link/tls/listen_certificate"])
        assert Path(cert).name == "worker-s3.pem"
    finally:
        stop.set()
        thread.join(10)
    assert codes == [0]
