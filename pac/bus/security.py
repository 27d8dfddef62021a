"""The security profile (docs/architecture.md §7): mutual TLS on every link and Zenoh access
control by
certificate common name.

Identities
----------
Every process presents a certificate signed by the deployment's own CA; its common name is the
process's identity: ``plant``, ``worker-<wid>``, ``fusion-<fid>``, ``observer`` (``pac
monitor``, ``pac record``, ``pac foxglove``), ``router`` (the hub of ``pac run`` and a ``pac
router``: transit) and optionally ``operator`` (heading commands). :func:`issue` writes them
(``pac certs``); every certificate's subject alternative names are ``localhost``,
``127.0.0.1`` and the deployment's host addresses, so that a link to any of them verifies.

What each identity may do
-------------------------
zenoh enforces access control on the messages a session *receives* from a neighbour
(ingress) and *sends* to one (egress), matching the neighbour by the common name of the
certificate it presented on the link; nothing but the immediate neighbour is known. In the
peer mesh every process has a direct link to every other one, so every process carries the
same rules and refuses what an unauthorized neighbour sends it. Default: deny. Ingress, from
a neighbour with identity I, on ``pac/<vehicle>/``:

==================  =====================================================================
``plant``           put ``plant/**`` (measurement, truth, probe); token ``alive/plant/plant``
``worker-<wid>``    put ``worker/<wid>/report``, ``ready/worker/<wid>``; token
                    ``alive/worker/<wid>``
``fusion-<fid>``    put ``fusion/<fid>/control``, ``fusion/<fid>/bank``,
                    ``ready/fusion/<fid>``; declare the
                    queryable and reply on
                    ``fusion/<fid>/state``; token ``alive/fusion/<fid>``
``observer``        its own tokens ``alive/monitor/observer`` and ``alive/recorder/observer``
                    (no other identity's, no other id); no put, no reply
``operator``        put ``cmd/heading``
``router``          everything (it forwards others' messages, checked by its own ingress)
every identity      declare subscribers on ``**``, liveliness subscribers on ``alive/**``;
(every certificate  query ``fusion/*/state``; liveliness queries on ``alive/**``
in the directory)
==================  =====================================================================

Egress, to any identity: every message on ``pac/<vehicle>/**`` (what a neighbour may *send*
is decided where it is received). A neighbour whose certificate is not signed by the CA never
gets a link (the TLS handshake fails); one with an unknown common name matches no subject and
gets the default, deny. Only ``tls`` links are allowed (``transport/link/protocols``), so no
plaintext listener can be opened in this profile.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import msgspec.structs

from pac import files, wire
from pac.bus.config import BusConfig
from pac.core import checks

CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca.key"
PLANT: Final = "plant"
OBSERVER: Final = "observer"
ROUTER: Final = "router"
OPERATOR: Final = "operator"
WORKER_PREFIX: Final = "worker-"
FUSION_PREFIX: Final = "fusion-"
DEFAULT_DAYS: Final = 365
ALWAYS_IN_SAN: Final = ("localhost", "127.0.0.1")

#: Every ACL message kind of zenoh 1.x (zenoh-config ``AclMessage``).
ACL_MESSAGES: Final = ("put", "delete", "declare_subscriber", "query", "declare_queryable",
                       "reply", "liveliness_token", "declare_liveliness_subscriber",
                       "liveliness_query")

_IDENTITY_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_TLS: Final = "tls/"


class SecurityError(ValueError):
    """Certificate material or a secure configuration is missing or invalid; the message
    names the file, field or value."""


# ---------------------------------------------------------------------------------------------
# identities


def worker_identity(wid: str) -> str:
    """``worker-<wid>``, ``wid`` by the one id rule (:data:`pac.core.checks.ID_PATTERN`)."""
    with checks.reported_as(SecurityError):
        return _checked(WORKER_PREFIX + checks.identifier(wid, "wid"))


def fusion_identity(fid: str) -> str:
    """``fusion-<fid>``, ``fid`` by the one id rule (:data:`pac.core.checks.ID_PATTERN`)."""
    with checks.reported_as(SecurityError):
        return _checked(FUSION_PREFIX + checks.identifier(fid, "fid"))


def identity_for(role: str, ident: str | None = None) -> str:
    """The identity a process of ``role`` (a role of :mod:`pac.wire` or a ``pac`` command name)
    runs as: ``plant``; ``worker-<id>``; ``fusion-<id>``; ``router``; ``observer`` for the
    monitor, the recorder and a run's hub."""
    if role == wire.ROLE_PLANT:
        return PLANT
    if role in (wire.ROLE_WORKER, wire.ROLE_FUSION):
        if not ident:
            raise SecurityError(f"identity of a {role}: needs its id, got {ident!r}")
        return worker_identity(ident) if role == wire.ROLE_WORKER else fusion_identity(ident)
    if role == ROUTER:
        return ROUTER
    if role in (wire.ROLE_MONITOR, wire.ROLE_RECORDER, OBSERVER, "record", "run"):
        return OBSERVER
    raise SecurityError(f"identity for role {role!r}: unknown role")


def mesh_identities(workers: Iterable[str], fusion: Iterable[str], *, router: bool = True,
                    operator: bool = False) -> list[str]:
    """The identities of one deployment, in a stable order; ``router`` is the hub's of ``pac
    run`` (a zenoh router) and a ``pac router``'s."""
    out = [PLANT, *(fusion_identity(f) for f in fusion), *(worker_identity(w) for w in workers),
           OBSERVER]
    out += [ROUTER] if router else []
    out += [OPERATOR] if operator else []
    dupes = sorted({i for i in out if out.count(i) > 1})
    if dupes:
        raise SecurityError(f"identities: {dupes[0]!r} given twice")
    return out


def _checked(identity: str) -> str:
    if not isinstance(identity, str) or not _IDENTITY_RE.fullmatch(identity):
        raise SecurityError(f"identity {identity!r}: use 1-64 of [A-Za-z0-9_.-], starting with "
                            f"a letter or digit")
    return identity


def certificate_files(certs_dir: Path | str, identity: str) -> tuple[Path, Path]:
    """``(DIR/<identity>.pem, DIR/<identity>.key)``."""
    d = Path(certs_dir)
    return d / f"{_checked(identity)}.pem", d / f"{identity}.key"


def require(certs_dir: Path | str, identities: Iterable[str]) -> None:
    """Raise :class:`SecurityError` naming what is missing unless ``certs_dir`` holds the CA
    certificate and a certificate and key for every identity."""
    d = Path(certs_dir)
    missing = [] if (d / CA_CERT).is_file() else [CA_CERT]
    for ident in identities:
        missing += [p.name for p in certificate_files(d, ident) if not p.is_file()]
    if missing:
        raise SecurityError(f"--secure {str(d)!r}: missing {', '.join(missing)} (make them "
                            f"with `pac certs --out {d}`)")


def identities_in(certs_dir: Path | str) -> list[str]:
    """The identities whose certificates are in ``certs_dir`` (every ``*.pem`` but the CA's):
    the subjects of the access-control rules. A host needs every identity's certificate (they
    are public) but only its own processes' keys."""
    d = Path(certs_dir)
    if not (d / CA_CERT).is_file():
        raise SecurityError(f"--secure {str(d)!r}: no {CA_CERT} (make the certificates with "
                            f"`pac certs --out {d}`)")
    return sorted(p.stem for p in d.glob("*.pem")
                  if p.name != CA_CERT and _IDENTITY_RE.fullmatch(p.stem))


# ---------------------------------------------------------------------------------------------
# certificates


@dataclass(frozen=True)
class Issued:
    """What :func:`issue` wrote."""

    ca: Path
    certificates: tuple[Path, ...]
    new_ca: bool


def _san_names(hosts: Iterable[str]) -> list[Any]:
    from cryptography import x509

    names: list[Any] = []
    seen: set[str] = set()
    for host in (*ALWAYS_IN_SAN, *hosts):
        host = host.strip().strip("[]")
        if not host or host in seen:
            continue
        seen.add(host)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9.-]{1,253}", host) or re.fullmatch(r"[0-9.]+", host):
                raise SecurityError(f"--hosts: {host!r} is neither an IP address nor a host "
                                    f"name") from None
            names.append(x509.DNSName(host))
    return names


def _write_private(path: Path, data: bytes) -> None:
    files.write_bytes(path, data, mode=0o600)


def issue(out: Path | str, identities: Sequence[str], *, hosts: Sequence[str] = (),
          days: int = DEFAULT_DAYS, force: bool = False, reuse_ca: bool = False) -> Issued:
    """Write a CA (``ca.pem``, ``ca.key``) and, per identity, ``<identity>.pem`` (certificate,
    CN = identity, SAN = localhost, 127.0.0.1 and ``hosts``, usable as TLS server and client)
    and ``<identity>.key`` (PKCS#8, mode 0600). Keys are EC P-256, signatures ECDSA-SHA256.

    An existing CA is never overwritten unless ``force``; with ``reuse_ca`` it signs the new
    certificates instead (to add an identity to a deployment)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise SecurityError(f"--days: expected an integer >= 1, got {days!r}")
    if force and reuse_ca:
        raise SecurityError("--force and --reuse-ca: choose one (replace the CA, or keep it)")
    idents = [_checked(i) for i in identities]
    if not idents:
        raise SecurityError("no identity to issue a certificate for")
    if CA_CERT[:-4] in idents:
        raise SecurityError("identity 'ca' is reserved for the CA")
    d = Path(out)
    ca_cert_path, ca_key_path = d / CA_CERT, d / CA_KEY
    exists = ca_cert_path.exists() or ca_key_path.exists()
    if exists and not (force or reuse_ca):
        raise SecurityError(f"{ca_cert_path}: a CA already exists; --force replaces it (and "
                            f"invalidates every certificate it signed), --reuse-ca signs the "
                            f"new certificates with it")
    sans = _san_names(hosts)
    d.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    not_before, not_after = now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)
    pem = serialization.Encoding.PEM

    if reuse_ca:
        try:
            ca_cert = x509.load_pem_x509_certificate(ca_cert_path.read_bytes())
            ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        except (OSError, ValueError) as exc:
            raise SecurityError(f"--reuse-ca: cannot load {ca_cert_path} / {ca_key_path}: "
                                f"{exc}") from None
        if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
            raise SecurityError(f"{ca_key_path}: expected an EC private key")
        new_ca = False
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "pac deployment CA")])
        ca_cert = (
            x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
            .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write_private(ca_key_path, ca_key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        files.write_bytes(ca_cert_path, ca_cert.public_bytes(pem))
        new_ca = True

    written = []
    for ident in idents:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ident)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(min(not_after, ca_cert.not_valid_after_utc))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=True, key_cert_sign=False, crl_sign=False,
                encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        cert_path, key_path = certificate_files(d, ident)
        _write_private(key_path, key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        files.write_bytes(cert_path, cert.public_bytes(pem))
        written.append(cert_path)
    return Issued(ca=ca_cert_path, certificates=tuple(written), new_ca=new_ca)


def common_name(cert_file: Path | str) -> str:
    """The common name of a PEM certificate (for checks and tests)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(cn[0].value) if cn else ""


# ---------------------------------------------------------------------------------------------
# access control


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str],
          key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": list(flows),
            "messages": list(messages), "key_exprs": list(key_exprs)}


def access_control(identities: Iterable[str], vehicle: str = wire.DEFAULT_VEHICLE
                   ) -> dict[str, Any]:
    """The ``access_control`` section for a mesh of ``identities`` (see the module docstring):
    default deny, one subject per identity (``cert_common_names``), one policy per identity
    naming the rules it is granted."""
    v = wire.vehicle_prefix(vehicle)
    rules = [
        _rule("egress", ACL_MESSAGES, ["egress"], [f"{v}/**"]),
        _rule("observe", ["declare_subscriber"], ["ingress"], [f"{v}/**"]),
        _rule("observe-liveliness", ["declare_liveliness_subscriber", "liveliness_query"],
              ["ingress"], [f"{v}/alive/**"]),
        _rule("query-state", ["query"], ["ingress"], [f"{v}/fusion/*/state"]),
    ]
    common = ["egress", "observe", "observe-liveliness", "query-state"]
    subjects, policies = [], []
    for ident in sorted(set(identities)):
        granted = list(common)
        own: list[dict[str, Any]] = []
        if ident == PLANT:
            own = [_rule("plant-publish", ["put"], ["ingress"], [f"{v}/plant/**"]),
                   _rule("plant-token", ["liveliness_token"], ["ingress"],
                         [wire.alive_key(vehicle, wire.ROLE_PLANT, PLANT)])]
        elif ident.startswith(WORKER_PREFIX):
            wid = ident[len(WORKER_PREFIX):]
            own = [_rule(f"{ident}-report", ["put"], ["ingress"],
                         [wire.worker_report_key(vehicle, wid),
                          wire.ready_key(vehicle, wire.ROLE_WORKER, wid)]),
                   _rule(f"{ident}-token", ["liveliness_token"], ["ingress"],
                         [wire.alive_key(vehicle, wire.ROLE_WORKER, wid)])]
        elif ident.startswith(FUSION_PREFIX):
            fid = ident[len(FUSION_PREFIX):]
            own = [_rule(f"{ident}-control", ["put"], ["ingress"],
                         [wire.fusion_control_key(vehicle, fid),
                          wire.fusion_bank_key(vehicle, fid),
                          wire.ready_key(vehicle, wire.ROLE_FUSION, fid)]),
                   _rule(f"{ident}-state", ["declare_queryable", "reply"], ["ingress"],
                         [wire.fusion_state_key(vehicle, fid)]),
                   _rule(f"{ident}-token", ["liveliness_token"], ["ingress"],
                         [wire.alive_key(vehicle, wire.ROLE_FUSION, fid)])]
        elif ident == OBSERVER:
            own = [_rule("observer-token", ["liveliness_token"], ["ingress"],
                         [wire.alive_key(vehicle, wire.ROLE_MONITOR, OBSERVER),
                          wire.alive_key(vehicle, wire.ROLE_RECORDER, OBSERVER)])]
        elif ident == OPERATOR:
            own = [_rule("operator-command", ["put"], ["ingress"],
                         [wire.heading_cmd_key(vehicle)])]
        elif ident == ROUTER:
            own = [_rule("router-transit", ACL_MESSAGES, ["ingress"], [f"{v}/**"])]
        rules += own
        granted += [r["id"] for r in own]
        subjects.append({"id": f"id:{ident}", "cert_common_names": [ident]})
        policies.append({"id": f"policy:{ident}", "subjects": [f"id:{ident}"],
                         "rules": granted})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------------------------------
# bus configuration


def _tls_pairs(d: Path, identity: str) -> list[tuple[str, str]]:
    ca = d / CA_CERT
    cert, key = certificate_files(d, identity)
    tls = "transport/link/tls"
    return [
        ("transport/link/protocols", json.dumps(["tls"])),
        (f"{tls}/root_ca_certificate", json.dumps(str(ca))),
        (f"{tls}/listen_certificate", json.dumps(str(cert))),
        (f"{tls}/listen_private_key", json.dumps(str(key))),
        (f"{tls}/connect_certificate", json.dumps(str(cert))),
        (f"{tls}/connect_private_key", json.dumps(str(key))),
        (f"{tls}/enable_mtls", "true"),
        (f"{tls}/verify_name_on_connect", "true"),
    ]


def tls_overrides(certs_dir: Path | str, identity: str) -> list[tuple[str, str]]:
    """The ``transport/link/...`` insertions: tls only, this identity's certificate on both
    sides of every link, the CA for both, client certificates required (mTLS)."""
    d = Path(certs_dir).resolve()
    cert, key = certificate_files(d, identity)
    for path, what in ((d / CA_CERT, "the CA certificate"), (cert, f"{identity}'s certificate"),
                       (key, f"{identity}'s private key")):
        if not path.is_file():
            raise SecurityError(f"--secure {str(certs_dir)!r}: no {path.name} ({what}); make it "
                                f"with `pac certs`")
    return _tls_pairs(d, identity)


def overrides(certs_dir: Path | str, identity: str, vehicle: str = wire.DEFAULT_VEHICLE,
              identities: Iterable[str] | None = None) -> tuple[tuple[str, str], ...]:
    """Every :attr:`BusConfig.overrides` pair of the profile for one process: TLS (see
    :func:`tls_overrides`) and ``access_control`` over the identities of ``certs_dir``
    (or ``identities``)."""
    idents = list(identities) if identities is not None else identities_in(certs_dir)
    if identity not in idents:
        raise SecurityError(f"identity {identity!r}: no certificate in {str(certs_dir)!r} "
                            f"(has: {', '.join(idents) or 'none'})")
    return (*tls_overrides(certs_dir, identity),
            ("access_control", json.dumps(access_control(idents, vehicle))))


def plaintext_endpoints(cfg: BusConfig) -> list[str]:
    """The connect and listen endpoints of ``cfg`` that are not ``tls/...``."""
    return [ep for ep in (*cfg.connect, *cfg.listen) if not ep.startswith(_TLS)]


def secure(cfg: BusConfig, certs_dir: Path | str, identity: str,
           vehicle: str = wire.DEFAULT_VEHICLE) -> BusConfig:
    """``cfg`` in the security profile as ``identity``: every endpoint must be ``tls/...``;
    the profile's insertions are added after ``cfg``'s own overrides (so they win)."""
    bad = plaintext_endpoints(cfg)
    if bad:
        raise SecurityError(f"secure profile: endpoint {bad[0]!r} is not tls/HOST:PORT "
                            f"(every listen and connect endpoint must be tls)")
    return msgspec.structs.replace(
        cfg, overrides=(*cfg.overrides, *overrides(certs_dir, identity, vehicle)))


def zenoh_document(certs_dir: str, identity: str, identities: Iterable[str], *,
                   connect: Sequence[str], listen: Sequence[str] = (),
                   vehicle: str = wire.DEFAULT_VEHICLE, mode: str = "peer") -> dict[str, Any]:
    """A whole zenoh json5 configuration (as a dict) of the profile for a process that is not
    ``pac`` (``zenohd``, a zenoh example program; an observer is a ``client`` of the hub), with
    ``certs_dir`` written as given (e.g. relative): what ``deploy/secure/*.json5`` hold.
    Checks nothing on disk."""
    doc: dict[str, Any] = {"mode": mode, "connect": {"endpoints": list(connect)},
                           "listen": {"endpoints": list(listen)},
                           "scouting": {"multicast": {"enabled": False}}}
    pairs = [*_tls_pairs(Path(certs_dir), identity),
             ("access_control", json.dumps(access_control(identities, vehicle)))]
    for path, value in pairs:
        node = doc
        *parents, leaf = path.split("/")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = json.loads(value)
    return doc
