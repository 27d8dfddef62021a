"""Start and supervise one machine's share of a distributed deployment, from a launch manifest
(docs/architecture.md §7 "Across machines").

MANIFEST (TOML, see deploy/manifest.py) names the hosts, their zenoh endpoints and which
roles run where (the plant and replicas listen on their host's ports, workers dial them and
the hub, gossip off); run `pac launch MANIFEST --host NAME` on each machine. Each process is a
`pac plant|worker|fusion|router ...` command (so `ps` tells them apart), restarted with
exponential back-off when it dies; SIGINT (Ctrl-C), SIGTERM or SIGHUP stops them all
(SIGTERM, then SIGKILL after --stop-timeout) and exits 0. If this command is killed
outright, its processes die with it. A launched plant runs its scenario in real time and
then keeps the vehicle on its last heading command until stopped.

examples:
  pac launch deploy/examples/local.toml --host plant --dry-run
  pac launch deploy/examples/netns.toml --host west --log-dir logs/west
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path

from pac import runtime, wire
from pac.bus import Bus, client_config, open_if_answered, security
from pac.deploy import manifest
from pac.deploy.bank import BankFollower
from pac.deploy.supervisor import STOP_TIMEOUT_S, ProcessSpec, Supervisor, run_supervised
from pac.runtime import positive_float


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", metavar="MANIFEST", type=Path, help="launch manifest (TOML)")
    p.add_argument("--host", required=True, metavar="NAME",
                   help="which of the manifest's hosts this machine is")
    p.add_argument("--log-dir", type=Path, metavar="DIR", default=None,
                   help="write each process's output to DIR/<process>.log "
                        "(default: this terminal)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the command lines, one per process, and exit")
    p.add_argument("--stop-timeout", type=positive_float, default=STOP_TIMEOUT_S,
                   metavar="SECONDS", help="on stop, SIGKILL what is still up after SIGTERM "
                                           "and this long (default %(default)s)")
    runtime.add_option(p, runtime.Network, "log_level")


def run(args: argparse.Namespace) -> int:
    try:
        m = manifest.load(args.manifest)
        specs = m.processes_for(args.host)
    except manifest.ManifestError as exc:
        from pac.cli.args import CliError

        raise CliError(str(exc)) from None
    if args.dry_run:
        for spec in specs:
            print(shlex.join(spec.argv))
        return 0
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO), stream=sys.stderr,
        format=f"%(asctime)s launch[{args.host}] %(levelname)s %(message)s",
    )
    log = logging.getLogger("pac.launch")
    log.info("%s: host %s runs %s", m.source, args.host, ", ".join(s.name for s in specs))
    if not m.loop_scenario.bank.moving:
        code = run_supervised(specs, stop_timeout=args.stop_timeout, log_dir=args.log_dir)
    else:
        code = run_following_the_bank(m, args, specs)
    log.info("stopped (exit %d)", code)
    return code


def run_following_the_bank(m: manifest.Manifest, args: argparse.Namespace,
                           specs: list[ProcessSpec]) -> int:
    """A moving bank: this launcher's own session follows the replicas' Bank keys, and the
    host that runs a move's retired worker starts the newcomer (docs/protocol.md §6.9). The
    session is a client of the run's hub, as an observer's is (the hub forwards every key to
    its clients); it opens once the hub answers, tried on each poll, so that the launcher's
    processes start at once."""
    sc = m.scenario
    bus_cfg = client_config(str(m.hub.endpoint))
    if m.security is not None:  # it only subscribes: an observer
        bus_cfg = security.secure(bus_cfg, m.security.dir, security.OBSERVER, sc.vehicle)
    buses: list[Bus] = []
    holder: list[BankFollower] = []

    def poll(sup: Supervisor) -> None:
        if not buses:
            bus = open_if_answered(bus_cfg)
            if bus is None:
                return  # the hub is not up yet: next poll
            buses.append(bus)
            holder.append(BankFollower(
                m.loop_scenario, sc.run_id, m.fusion_ids, sup,
                lambda added, k, index: m.newcomer_spec(args.host, added, k, index)))
            buses[0].subscribe(wire.fusion_banks_expr(sc.vehicle), holder[0].on_bank)
            buses[0].subscribe(wire.fusion_controls_expr(sc.vehicle), holder[0].on_control)
        holder[0].follow()

    try:
        return run_supervised(specs, stop_timeout=args.stop_timeout, log_dir=args.log_dir,
                              on_poll=poll)
    finally:
        for bus in buses:
            bus.close()
