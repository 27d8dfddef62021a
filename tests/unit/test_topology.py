"""The links of ``pac run``'s loop (docs/architecture.md §7, "Topology"): read from the command
lines the run gives its processes, as each process parses them back. Every worker dials the
plant, every replica and the hub and listens nowhere; no two processes hold two links; the hub
is a router; observers attach as clients."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import pytest

from pac import runtime
from pac.bus import BusConfig, free_tcp_ports
from pac.bus.config import LISTEN_PORTS
from pac.cli.main import build_parser
from pac.core import scenario
from pac.deploy.run import RunConfig, RunConfigError, hub_config, process_specs

ENDPOINT = "tcp/127.0.0.1:7447"


def sessions(cfg: RunConfig, tmp_path: Path) -> dict[str, BusConfig]:
    """Each process's session, parsed back from its command line; ``hub``: the run's own."""
    parser = build_parser()
    out = {"hub": hub_config(cfg)}
    for spec in process_specs(cfg, tmp_path / "rec"):
        args = parser.parse_args(list(spec.argv[spec.argv.index("pac.cli") + 1:]))
        out[spec.name] = runtime.network_config(runtime.network(args))
    return out


def links(buses: dict[str, BusConfig]) -> list[tuple[str, str]]:
    """Every (dialler, listener) pair of the loop."""
    owner = {ep: name for name, bus in buses.items() for ep in bus.listen}
    return [(name, owner[ep]) for name, bus in buses.items() for ep in bus.connect]


def test_workers_dial_the_plant_every_replica_and_the_hub_only(tmp_path: Path) -> None:
    cfg = RunConfig(scenario=scenario.load("sim1"), out=tmp_path, endpoint=ENDPOINT, fusion=3)
    buses = sessions(cfg, tmp_path)
    assert buses["hub"].mode == "router" and buses["hub"].listen == (ENDPOINT,)
    workers = [n for n in buses if n.startswith(("worker-", "spare-"))]
    assert len(workers) == 5  # j1..j4 and one spare
    for name in workers:
        assert buses[name].listen == () and not buses[name].gossip_scouting
        assert {b for a, b in links(buses) if a == name} == {
            "plant", "fusion-a", "fusion-b", "fusion-c", "hub"}
    assert all(not b.gossip_scouting for b in buses.values())


def test_no_pair_has_two_links_and_links_grow_linearly(tmp_path: Path) -> None:
    """Each worker or spare more adds F + 2 = 4 links, whatever the size: 4 per worker and
    spare, the plant's to the hub, replica a's to the hub and the plant, b's to those and a."""
    for spares in (1, 5, 20):
        cfg = RunConfig(scenario=scenario.load("sim1"), out=tmp_path, endpoint=ENDPOINT,
                        spares=spares)
        pairs = links(sessions(cfg, tmp_path))
        assert len({frozenset(p) for p in pairs}) == len(pairs), pairs  # one link a pair
        assert len(pairs) == 4 * (4 + spares) + 1 + 2 + 3


def test_observers_are_clients_of_the_endpoint_unless_they_listen() -> None:
    parser = build_parser()
    net = runtime.network(parser.parse_args(["monitor", "--connect", ENDPOINT]))
    assert runtime.bus_config(net) == BusConfig(mode="client", connect=(ENDPOINT,))
    net = runtime.network(parser.parse_args(["monitor", "--listen", "tcp/127.0.0.1:0"]))
    assert runtime.bus_config(net).mode == "peer"


@pytest.mark.parametrize(("ports", "why"), [((7001,), "expected 3"), ((7001, 7001, 7002),
                                             "distinct"), ((7001, 7002, 70000), "1..65535")])
def test_bad_ports_are_refused_naming_the_field(tmp_path: Path, ports: tuple[int, ...],
                                                why: str) -> None:
    with pytest.raises(RunConfigError, match=rf"ports = \[.*{why}"):
        RunConfig(scenario=scenario.load("sim1"), out=tmp_path, endpoint=ENDPOINT, ports=ports)


def test_free_ports_are_picked_once_per_run(tmp_path: Path) -> None:
    cfg = RunConfig(scenario=scenario.load("sim1"), out=tmp_path, endpoint=ENDPOINT)
    assert len(cfg.ports) == 3 and len(set(cfg.ports)) == 3
    assert cfg.plant_config(None).loop.bus.listen == (cfg.plant_endpoint,)
    assert all(a != b for a, b in pairwise(cfg.fusion_endpoints))


def test_drawn_ports_lie_below_the_ephemeral_range_and_never_repeat() -> None:
    """A listener's port is drawn below the kernel's ephemeral range (``ip_local_port_range``,
    which outgoing connections and ``:0`` listeners take their ports from), so no connection
    of the machine can take it between the draw and the bind; one process never draws the same
    port twice."""
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    drawn = [p for _ in range(50) for p in free_tcp_ports(4)]
    assert len(set(drawn)) == len(drawn)
    assert all(LISTEN_PORTS.start <= p < min(LISTEN_PORTS.stop, low) for p in drawn), drawn
