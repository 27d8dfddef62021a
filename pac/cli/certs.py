"""Make the certificates of the security profile (docs/architecture.md §7,
deploy/secure/README.md): a CA of
the deployment's own and one certificate per identity — plant, fusion-<FID>, worker-<WID>
(a moving bank: worker-s<INDEX> per slot, which a newcomer takes over from the worker it
replaces), observer (monitor, recorder), router (the hub of `pac run`, a `pac router`),
optionally operator.

Writes DIR/ca.pem, DIR/ca.key and DIR/<identity>.pem, DIR/<identity>.key (EC P-256, keys
mode 0600). The identity is the certificate's common name, which the access-control rules
match; every certificate also names localhost, 127.0.0.1 and the --hosts addresses. An
existing CA is never overwritten without --force (--reuse-ca signs new certificates with it).
Hand every host ca.pem and all the *.pem (public), and only its own processes' keys.

examples:
  pac certs --out certs
  pac certs --out certs --scenario sim1 --fusion a,b,c
  pac certs --out certs --manifest deploy/secure/netns.toml
  pac certs --out certs --workers j5 --fusion "" --no-plant --no-observer --reuse-ca
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pac import wire
from pac.bus import security
from pac.core import scenario
from pac.runtime import positive_int


def _ids(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="directory to write the CA and the certificates to")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--workers", type=_ids, metavar="J1,J2,...",
                     help="worker (hypothesis) ids (default: those of --scenario)")
    who.add_argument("--scenario", default=None, metavar="SCENARIO",
                     help="take the worker ids from this scenario's hypotheses, or a moving "
                          "bank's slots s0, s1, ... (default sim2)")
    who.add_argument("--manifest", type=Path, default=None, metavar="FILE",
                     help="take workers, fusion ids and host addresses from a launch manifest")
    p.add_argument("--fusion", type=_ids, default=None, metavar="A,B,...",
                   help="fusion replica ids (default a,b; with --manifest, the manifest's)")
    p.add_argument("--hosts", type=_ids, default=[], metavar="ADDR,...",
                   help="more addresses or host names every certificate names (besides "
                        "localhost and 127.0.0.1)")
    p.add_argument("--operator", action="store_true",
                   help="also an `operator` identity (may publish heading commands)")
    p.add_argument("--no-plant", dest="plant", action="store_false",
                   help="no plant certificate (with --reuse-ca, to add identities)")
    p.add_argument("--no-observer", dest="observer", action="store_false",
                   help="no observer certificate (with --reuse-ca, to add identities)")
    p.add_argument("--no-router", dest="router", action="store_false",
                   help="no router certificate (with --reuse-ca, to add identities)")
    p.add_argument("--days", type=positive_int, default=security.DEFAULT_DAYS, metavar="N",
                   help="validity in days (default %(default)s)")
    ca = p.add_mutually_exclusive_group()
    ca.add_argument("--force", action="store_true",
                    help="replace an existing CA (every certificate it signed stops working)")
    ca.add_argument("--reuse-ca", action="store_true",
                    help="sign the new certificates with the CA already in DIR")


def identities(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """``(identities, host addresses)`` asked for by the command line."""
    hosts = list(args.hosts)
    if args.manifest is not None:
        from pac.deploy import manifest

        m = manifest.load(args.manifest)
        workers = wire.worker_key_ids(m.hypothesis_ids, m.loop_scenario.bank.moving)
        fusion = m.fusion_ids
        hosts += [h.address for h in m.hosts]
    else:
        if args.workers is not None:
            workers = args.workers
        else:  # a moving bank: one per slot, which its newcomers take over (security.md §12)
            sc = scenario.load(args.scenario or "sim2")
            workers = wire.worker_key_ids(sc.hypothesis_ids, sc.bank.moving)
        fusion = ["a", "b"]
    if args.fusion is not None:
        fusion = args.fusion
    out = security.mesh_identities(workers, fusion, operator=args.operator)
    drop = {security.PLANT} if not args.plant else set()
    drop |= {security.OBSERVER} if not args.observer else set()
    drop |= {security.ROUTER} if not args.router else set()
    return [i for i in out if i not in drop], hosts


def run(args: argparse.Namespace) -> int:
    idents, hosts = identities(args)
    issued = security.issue(args.out, idents, hosts=hosts, days=args.days, force=args.force,
                            reuse_ca=args.reuse_ca)
    print(f"{'new CA' if issued.new_ca else 'CA kept'}: {issued.ca}")
    for cert in issued.certificates:
        print(f"  {cert.stem:<14} {cert} (+ .key)")
    names = ", ".join(["localhost", "127.0.0.1", *hosts])
    print(f"  {len(issued.certificates)} certificates for {names}, valid {args.days} days")
    return 0
