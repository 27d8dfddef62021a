"""What a flood of foreign liveliness tokens costs a zenoh session, by its liveliness interest
and by the topology (the loop's peer mesh, or clients of a router).

    .venv/bin/python bench/bench_tokens.py                  # 20 000 tokens (10-20 min here)
    .venv/bin/python bench/bench_tokens.py --tokens 5000

One mesh per topology, on a free loopback port: the hub (a peer listening on the endpoint, as
``pac run``'s own session; or a zenoh router), and one OS process per interest — no liveliness
subscriber, ``alive/worker/*``, one subscriber per id of sim1's bank (``alive/worker/j1`` …
``j4``, fusion's since it watches its bank's ids only), ``alive/**`` — each a peer that
connects to the hub and listens for gossip (the loop's processes), or a zenoh client of the
router; in the security profile the hub is ``observer`` and every peer ``fusion-a``
(certificates of a fresh CA in a temporary directory). ``pac run``'s topology as it is:
"explicit links" — the hub a router with gossip off, one peer per interest linked to it as
the loop's processes are, a client watching ``alive/**`` (an observer), the attacker a client
of the hub; "dialled directly" — a listening peer (the plant's or a replica's port) that the
attacker dials as a peer; each also with ``, ACL``: that hub or listener refusing tokens
outside the run's keys (:func:`token_acl`). An outside session (a peer of the mesh, which
anyone holding its endpoints can be; a client or a dialling peer in those topologies) then
declares ``--tokens`` tokens ``alive/worker/f<i>``; every
process's VmRSS (/proc) is sampled every 0.2 s until ``--settle`` s after the last one, and
each process counts the liveliness events its callbacks got. Prints one markdown table row per
process: its baseline and peak RSS, the growth, the events. Every process is ended by its pid
(its stdin closed, then SIGKILL after 10 s); every session is closed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.bus import BusConfig, ZenohBus, free_tcp_port, peer_config, security

V = wire.DEFAULT_VEHICLE
BANK = ("j1", "j2", "j3", "j4")  # sim1's worker ids
INTERESTS = {
    "none": (),
    "alive/worker/*": (wire.alive_expr(V, wire.ROLE_WORKER),),
    "the bank's ids": tuple(wire.alive_key(V, wire.ROLE_WORKER, w) for w in BANK),
    "alive/**": (wire.alive_expr(V),),
}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


#: zenoh's access-control message kinds but tokens (pac.bus.security.ACL_MESSAGES)
NOT_TOKENS = tuple(m for m in security.ACL_MESSAGES if m != "liveliness_token")


def token_acl(allowed: tuple[str, ...]) -> str:
    """An ``access_control`` section for any neighbour (a subject with no property matches
    every one): every message kind on every key, liveliness tokens only on ``allowed``
    (default deny; zenoh lets a deny rule win over an allow, so "all tokens but these" needs
    the default)."""
    rules = [{"id": "all-but-tokens", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": list(NOT_TOKENS), "key_exprs": ["**"]},
             {"id": "tokens-out", "permission": "allow", "flows": ["egress"],
              "messages": ["liveliness_token"], "key_exprs": ["**"]},
             {"id": "run-tokens-in", "permission": "allow", "flows": ["ingress"],
              "messages": ["liveliness_token"], "key_exprs": list(allowed)}]
    return json.dumps({"enabled": True, "default_permission": "deny", "rules": rules,
                       "subjects": [{"id": "anyone"}],
                       "policies": [{"id": "anyone", "subjects": ["anyone"],
                                     "rules": [r["id"] for r in rules]}]})


#: the run's own tokens of sim1's loop: what the ACL variants admit
RUN_TOKENS = (wire.alive_key(V, wire.ROLE_PLANT, "plant"),
              *(wire.alive_key(V, wire.ROLE_WORKER, w) for w in BANK),
              *(wire.alive_key(V, wire.ROLE_FUSION, f) for f in ("a", "b")))


def session_config(kind: str, endpoint: str) -> BusConfig:
    """``hub`` (a listening peer), ``router``, ``peer`` (connects, listens for gossip) or
    ``client``; ``secure-hub`` and ``secure-peer``: the hub as ``observer`` and a peer as
    ``fusion-a`` in the security profile, with the certificates of ``$PAC_BENCH_CERTS``."""
    acl = (("access_control", token_acl(RUN_TOKENS)),) if kind.endswith("+acl") else ()
    kind = kind.removesuffix("+acl")
    if kind == "router":
        return BusConfig(mode="router", listen=(endpoint,), overrides=acl)
    if kind == "hub-router":  # pac run's hub: a router on explicit links, gossip off
        return BusConfig(mode="router", listen=(endpoint,), gossip_scouting=False,
                         overrides=acl)
    if kind == "link-peer":  # a process of pac run's loop: a peer dialling the hub
        return BusConfig(connect=(endpoint,), gossip_scouting=False)
    if kind == "listener":  # the plant or a replica: a peer on a port of its own
        return BusConfig(listen=(endpoint,), gossip_scouting=False, overrides=acl)
    if kind == "dialler":  # an outsider dialling the plant's or a replica's port
        return BusConfig(connect=(endpoint,), gossip_scouting=False)
    if kind == "client":
        return BusConfig(mode="client", connect=(endpoint,))
    if kind.startswith("secure-"):
        cfg = peer_config(endpoint, listen=kind == "secure-hub")
        ident = security.OBSERVER if kind == "secure-hub" else security.fusion_identity("a")
        return security.secure(cfg, os.environ["PAC_BENCH_CERTS"], ident)
    return peer_config(endpoint, listen=kind == "hub")


def child(kind: str, endpoint: str, interest: str) -> int:
    """One process: its session and its liveliness subscribers; prints ``ready``, then on
    each line of stdin the events counted, and exits when stdin closes."""
    events = [0]

    def count(key: str, up: bool) -> None:  # a zenoh thread: count only
        events[0] += 1

    with ZenohBus(session_config(kind, endpoint)) as bus:
        for expr in INTERESTS[interest]:
            bus.watch_liveliness(expr, count)
        print("ready", flush=True)
        for _ in sys.stdin:
            print(events[0], flush=True)
    return 0


TOPOLOGIES = ("peer mesh", "router", "secure, others' keys", "secure, own key",
              "explicit links", "explicit links, ACL", "dialled directly",
              "dialled directly, ACL")
#: topology: (the hub's kind, [(a member's kind, its interest)], the attacker's kind)
EXPLICIT = {
    "explicit links": ("hub-router", [*(("link-peer", i) for i in INTERESTS),
                                      ("client", "alive/**")], "client"),
    "explicit links, ACL": ("hub-router+acl", [*(("link-peer", i) for i in INTERESTS),
                                               ("client", "alive/**")], "client"),
    "dialled directly": ("listener", [], "dialler"),
    "dialled directly, ACL": ("listener+acl", [], "dialler"),
}


def measure(topology: str, n: int, settle: float) -> list[list[str]]:
    """``secure, ...``: the outside session is the ``observer`` identity, declaring tokens of
    other ids (``alive/monitor/f<i>``, refused on arrival) or ``n`` tokens of its own key
    ``alive/monitor/observer``."""
    secure = topology.startswith("secure")
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_tcp_port()}"
    if topology in EXPLICIT:
        hub, members, attacker_kind = EXPLICIT[topology]
        specs = [(hub, "alive/**" if hub.startswith("listener") else "none"), *members]
    else:
        hub, member = {"router": ("router", "client")}.get(
            topology, ("secure-hub", "secure-peer") if secure else ("hub", "peer"))
        specs = [(hub, "none"), *((member, i) for i in INTERESTS)]
        attacker_kind = "outside"
    procs: list[tuple[str, str, subprocess.Popen[str]]] = []
    rows: list[list[str]] = []
    try:
        for kind, interest in specs:
            p = subprocess.Popen([sys.executable, __file__, "--child", kind, endpoint, interest],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            procs.append((kind, interest, p))
            assert p.stdout is not None
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"{kind} ({interest}) did not start")
        outside = (session_config(attacker_kind, endpoint) if attacker_kind != "outside"
                   else peer_config(endpoint, listen=False))
        if secure:
            outside = security.secure(outside, os.environ["PAC_BENCH_CERTS"], security.OBSERVER)
        with ZenohBus(outside) as attacker:
            time.sleep(settle)  # the gossip links of the mesh come up (no event to wait on)
            base = {p.pid: rss_mb(p.pid) for _, _, p in procs}
            peak = dict(base)
            t0 = time.monotonic()
            tokens = []
            for i in range(n):
                key = (wire.alive_key(V, wire.ROLE_MONITOR, security.OBSERVER)
                       if topology == "secure, own key" else
                       wire.alive_key(V, wire.ROLE_MONITOR if secure else wire.ROLE_WORKER,
                                      f"f{i}"))
                tokens.append(attacker.declare_token(key))
                if i % 200 == 0:
                    peak = {pid: max(mb, rss_mb(pid)) for pid, mb in peak.items()}
            declared_s = time.monotonic() - t0
            end = time.monotonic() + settle
            while time.monotonic() < end:
                peak = {pid: max(mb, rss_mb(pid)) for pid, mb in peak.items()}
                time.sleep(0.2)
            for _, _, p in procs:
                assert p.stdin is not None and p.stdout is not None
                p.stdin.write("\n")
                p.stdin.flush()
                got = p.stdout.readline().strip()
                kind, interest = next((k, i) for k, i, q in procs if q is p)
                rows.append([topology, kind, interest, f"{base[p.pid]:.1f}",
                             f"{peak[p.pid]:.1f}", f"{peak[p.pid] - base[p.pid]:+.1f}", got,
                             f"{declared_s:.0f}"])
            for t in tokens:
                t.close()
    finally:
        for _, _, p in procs:
            if p.stdin is not None:
                p.stdin.close()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tokens", type=int, default=20_000)
    p.add_argument("--settle", type=float, default=5.0,
                   help="seconds before the flood (links) and after it (propagation)")
    p.add_argument("--topology", action="append", choices=TOPOLOGIES, default=[])
    p.add_argument("--child", nargs=3, metavar=("KIND", "ENDPOINT", "INTEREST"),
                   help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(*args.child)
    print(f"# {args.tokens} foreign tokens, load average {report.load1():.1f} at start, "
          f"{time.strftime('%Y-%m-%d %H:%M')}", flush=True)
    cols = ("topology", "process", "liveliness interest", "RSS before [MB]", "peak [MB]",
            "growth [MB]", "events", "flood [s]")
    print(report.table_row(cols), report.table_rule(len(cols)), sep="\n", flush=True)
    with tempfile.TemporaryDirectory(prefix="pac-bench-tokens-") as certs:
        security.issue(Path(certs), [security.OBSERVER, security.fusion_identity("a")])
        os.environ["PAC_BENCH_CERTS"] = certs  # the children's certificates
        for topology in args.topology or TOPOLOGIES:
            for row in measure(topology, args.tokens, args.settle):
                print(report.table_row(row), flush=True)
    print(f"\nload average {report.load1():.1f} at the end", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
