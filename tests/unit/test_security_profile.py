"""The security profile's files and configurations, without a session (docs/architecture.md §7
"Security profile", pac/bus/security.py): the certificates ``pac certs`` issues, the zenoh
overrides and access-control table of each identity, the observer's example file, and the TLS-only
endpoints of every process a secure run or manifest starts. The sessions, refused clients and
secure loops are tests/system/test_secure.py.

References: what each identity may do is the table in pac/bus/security.py's docstring; the
example is deploy/secure/observer.json5.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from pki import certs_args, issue_certs

from pac import runtime, wire
from pac.bus import BusConfig, security
from pac.cli import certs as certs_command
from pac.cli.main import build_parser
from pac.core import scenario
from pac.deploy import manifest
from pac.deploy.run import RunConfig, hub_config, process_specs
from pac.fusion import command as fusion_command
from pac.plant import command as plant_command
from pac.workers import command as worker_command

REPO = Path(__file__).resolve().parents[2]
SECURE_EXAMPLES = REPO / "deploy" / "secure"
V = wire.DEFAULT_VEHICLE


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``pac certs`` output for sim1's workers and fusion a, b."""
    return issue_certs(tmp_path_factory.mktemp("pki") / "mesh")


# ---------------------------------------------------------------------------------------------
# pac certs


def test_certs_names_every_identity_and_host_and_chains_to_the_ca(tmp_path: Path) -> None:
    from cryptography import x509

    out = tmp_path / "c"
    assert certs_command.run(certs_args("--out", str(out), "--workers", "j1,j2", "--fusion",
                                        "a", "--hosts", "10.231.0.1,auv.local",
                                        "--days", "3")) == 0
    expected = ["fusion-a", "observer", "plant", "router", "worker-j1", "worker-j2"]
    assert security.identities_in(out) == expected
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for ident in expected:
        cert = x509.load_pem_x509_certificate((out / f"{ident}.pem").read_bytes())
        assert security.common_name(out / f"{ident}.pem") == ident
        cert.verify_directly_issued_by(ca)  # raises if not signed by the CA
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "auv.local"}
        assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {
            "127.0.0.1", "10.231.0.1"}
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).total_seconds() / 86400
        assert 3.0 <= days <= 3.1  # 3 days, from an hour ago (clock skew)
        assert (out / f"{ident}.key").stat().st_mode & 0o077 == 0  # 0600
    assert (out / "ca.key").stat().st_mode & 0o077 == 0


def test_certs_refuses_to_overwrite_a_ca_unless_forced(tmp_path: Path) -> None:
    out = tmp_path / "c"
    certs_command.run(certs_args("--out", str(out)))
    ca = (out / "ca.pem").read_bytes()
    with pytest.raises(security.SecurityError, match="already exists"):
        certs_command.run(certs_args("--out", str(out)))
    assert (out / "ca.pem").read_bytes() == ca
    certs_command.run(certs_args("--out", str(out), "--workers", "j5", "--fusion", "",
                                 "--no-plant", "--no-observer", "--no-router", "--reuse-ca"))
    assert (out / "ca.pem").read_bytes() == ca and (out / "worker-j5.pem").is_file()
    certs_command.run(certs_args("--out", str(out), "--force"))
    assert (out / "ca.pem").read_bytes() != ca


def test_certs_from_a_manifest_uses_its_ids_and_addresses(tmp_path: Path) -> None:
    out = tmp_path / "c"
    certs_command.run(certs_args("--out", str(out), "--manifest",
                                 str(SECURE_EXAMPLES / "netns.toml")))
    assert security.identities_in(out) == ["fusion-a", "fusion-b", "observer", "plant",
                                           "router", "worker-j1", "worker-j2", "worker-j3",
                                           "worker-j4"]
    from cryptography import x509

    san = x509.load_pem_x509_certificate((out / "worker-j3.pem").read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1", "10.231.0.1", "10.231.0.2", "10.231.0.3"}


# ---------------------------------------------------------------------------------------------
# the configuration


def test_overrides_are_zenoh_1x_keys_and_mtls_with_default_deny(mesh: Path) -> None:
    """zenoh's Config.insert_json5 refuses unknown keys: inserting them is the key check."""
    cfg = security.secure(BusConfig(listen=("tls/127.0.0.1:0",)), mesh, "worker-j1")
    z = cfg.to_zenoh()
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"] == str((mesh / "ca.pem").resolve())
    for side in ("listen", "connect"):
        assert tls[f"{side}_certificate"].endswith("/worker-j1.pem")
        assert tls[f"{side}_private_key"].endswith("/worker-j1.key")
    assert json.loads(z.get_json("transport/link/protocols")) == ["tls"]
    acl = json.loads(z.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    names = {n for s in acl["subjects"] for n in s["cert_common_names"]}
    assert names == set(security.identities_in(mesh))


def granted(acl: dict[str, object], identity: str, message: str) -> set[str]:
    """Key expressions ``identity`` may send us as ``message`` (ingress)."""
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    subject = next(s["id"] for s in acl["subjects"]  # type: ignore[attr-defined]
                   if identity in s["cert_common_names"])
    out: set[str] = set()
    for p in acl["policies"]:  # type: ignore[attr-defined]
        if subject in p["subjects"]:
            for rid in p["rules"]:
                r = rules[rid]
                if "ingress" in r["flows"] and message in r["messages"]:
                    out |= set(r["key_exprs"])
    return out


def test_acl_grants_each_identity_exactly_its_table_row() -> None:
    acl = security.access_control(security.mesh_identities(["j1", "j2"], ["a"]), V)
    p = f"pac/{V}"
    assert granted(acl, "plant", "put") == {f"{p}/plant/**"}
    assert granted(acl, "worker-j1", "put") == {f"{p}/worker/j1/report",
                                                f"{p}/ready/worker/j1"}
    assert granted(acl, "fusion-a", "put") == {f"{p}/fusion/a/control", f"{p}/fusion/a/bank",
                                               f"{p}/ready/fusion/a"}
    assert granted(acl, "fusion-a", "declare_queryable") == {f"{p}/fusion/a/state"}
    assert granted(acl, "fusion-a", "reply") == {f"{p}/fusion/a/state"}
    for who in ("observer", "plant", "worker-j1"):
        assert granted(acl, who, "declare_queryable") == set()
        assert granted(acl, who, "reply") == set()
    for message in ("put", "delete"):
        assert granted(acl, "observer", message) == set()
    assert granted(acl, "observer", "liveliness_token") == {f"{p}/alive/monitor/observer",
                                                            f"{p}/alive/recorder/observer"}
    assert granted(acl, "worker-j2", "liveliness_token") == {f"{p}/alive/worker/j2"}
    for who in ("observer", "plant", "worker-j1", "fusion-a"):
        assert granted(acl, who, "declare_subscriber") == {f"{p}/**"}
        assert granted(acl, who, "declare_liveliness_subscriber") == {f"{p}/alive/**"}
        assert granted(acl, who, "query") == {f"{p}/fusion/*/state"}


def test_no_identity_may_put_a_batch_of_reports() -> None:
    """The security profile sends no WorkerReports (docs/security.md, "Batches of reports"):
    no identity's put rule matches a batch key, but the router's transit of what others may
    send (it routes; it publishes nothing of its own)."""
    ids = security.mesh_identities(["j1", "j2"], ["a"])
    acl = security.access_control(ids, V)
    batch = zenoh.KeyExpr(wire.worker_batch_key(V, "j1"))
    for who in ids:
        allowed = [e for e in granted(acl, who, "put") if zenoh.KeyExpr(e).intersects(batch)]
        assert allowed == ([f"pac/{V}/**"] if who == security.ROUTER else []), who


def test_observer_json5_example_is_what_the_generator_writes() -> None:
    text = (SECURE_EXAMPLES / "observer.json5").read_text()
    doc = json.loads("\n".join(ln for ln in text.splitlines() if not ln.startswith("//")))
    assert doc == security.zenoh_document(
        "deploy/secure/certs", security.OBSERVER,
        security.mesh_identities(["j1", "j2", "j3", "j4"], ["a", "b"]),
        connect=["tls/127.0.0.1:7447"], mode="client")
    zenoh.Config.from_file(str(SECURE_EXAMPLES / "observer.json5"))  # zenoh accepts it


# ---------------------------------------------------------------------------------------------
# no plaintext endpoint in the profile


def child_bus_configs(argvs: list[tuple[str, ...]]) -> list[BusConfig]:
    """The session each child command line really opens (parsed by pac's own parser, read by
    its role's command module)."""
    parser = build_parser()
    read = {"plant": plant_command.config, "worker": worker_command.config,
            "fusion": fusion_command.config, "router": runtime.router_config}
    out = []
    for argv in argvs:
        args = parser.parse_args(list(argv[argv.index("pac.cli") + 1:]))
        out.append(read[args.command](args).session())
    return out


def assert_tls_only(cfg: BusConfig) -> None:
    eps = (*cfg.listen, *cfg.connect)
    assert eps and all(ep.startswith("tls/") for ep in eps), cfg
    inserted = dict(cfg.insertions())
    assert json.loads(inserted["transport/link/protocols"]) == ["tls"]
    assert inserted["transport/link/tls/enable_mtls"] == "true"
    acl = json.loads(inserted["access_control"])
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_a_secure_run_opens_only_tls_endpoints(mesh: Path, tmp_path: Path) -> None:
    cfg = RunConfig(scenario=scenario.load("sim1"), out=tmp_path, secure=mesh,
                    endpoint="tls/127.0.0.1:7447")
    specs = process_specs(cfg, tmp_path / "rec.npz")
    assert all("--secure" in s.argv for s in specs)
    configs = child_bus_configs([s.argv for s in specs])
    for c in [hub_config(cfg), *configs]:
        assert_tls_only(c)
    # each child presents its role's certificate
    presented = [dict(c.insertions())["transport/link/tls/listen_certificate"] for c in configs]
    assert [Path(json.loads(p)).stem for p in presented] == [
        "plant", "worker-j1", "worker-j2", "worker-j3", "worker-j4", "fusion-a", "fusion-b"]
    with pytest.raises(security.SecurityError, match="not tls"):
        hub_config(replace(cfg, endpoint="tcp/127.0.0.1:7447"))


def test_a_secure_manifest_launches_only_tls_endpoints(tmp_path: Path) -> None:
    shutil.copy(SECURE_EXAMPLES / "netns.toml", tmp_path / "m.toml")
    certs_command.run(certs_args("--out", str(tmp_path / "certs"), "--manifest",
                                 str(tmp_path / "m.toml")))
    m = manifest.load(tmp_path / "m.toml")
    assert m.security is not None and m.security.dir == tmp_path / "certs"
    for host in m.host_names:
        for c in child_bus_configs([s.argv for s in m.processes_for(host)]):
            assert_tls_only(c)
    # a plaintext endpoint in a secure manifest: each process refuses to start on it
    text = (tmp_path / "m.toml").read_text().replace('"tls/10.231.0.2', '"tcp/10.231.0.2')
    (tmp_path / "m.toml").write_text(text)
    plain = manifest.load(tmp_path / "m.toml")
    naming = [s for h in plain.host_names for s in plain.processes_for(h)
              if "tcp/10.231.0.2:7448" in s.argv]  # fusion b's port, and all that dial it
    assert {s.name for s in naming} == {"fusion-b", "worker-j1", "worker-j2", "worker-j3",
                                        "worker-j4"}
    for spec in naming:
        with pytest.raises(security.SecurityError, match=r"tcp/10\.231\.0\.2:7448.*not tls"):
            child_bus_configs([spec.argv])
