"""``trisystem certs init|issue``: a CA and certificates that verify against it, with the names clients dial and
the robot id a robot certificate carries; bad requests fail naming what was wrong."""

from __future__ import annotations

import ipaddress
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from trisystem import certs, cli
from trisystem.tls import Peer


def load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def sans(cert: x509.Certificate) -> x509.SubjectAlternativeName:
    return cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value


def usages(cert: x509.Certificate) -> set[x509.ObjectIdentifier]:
    return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def test_init_and_issue_through_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "certs"
    assert cli.main(["certs", "init", "--dir", str(d)]) == 0
    assert cli.main(["certs", "issue", "server", "orchestrator", "--dir", str(d), "--host", "model-host",
                     "--ip", "192.0.2.2"]) == 0
    assert cli.main(["certs", "issue", "robot", "twin-0", "--dir", str(d)]) == 0
    assert cli.main(["certs", "issue", "client", "operator", "--dir", str(d)]) == 0
    assert "robot certificate" in capsys.readouterr().out
    ca = load(d / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ("orchestrator", "twin-0", "operator"):
        cert = load(d / f"{name}.pem")
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert (d / f"{name}.key").stat().st_mode & 0o777 == 0o600
    assert (d / "ca.key").stat().st_mode & 0o777 == 0o600

    server = load(d / "orchestrator.pem")
    assert sans(server).get_values_for_type(x509.DNSName) == ["orchestrator", "model-host", "localhost"]
    assert sans(server).get_values_for_type(x509.IPAddress) == [ipaddress.ip_address(a)
                                                                  for a in ("192.0.2.2", "127.0.0.1", "::1")]
    assert usages(server) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    robot = load(d / "twin-0.pem")
    uris = sans(robot).get_values_for_type(x509.UniformResourceIdentifier)
    assert uris == ["spiffe://trisystem/robot/twin-0"]
    assert Peer("192.0.2.1:1", uris=tuple(uris)).robot_id == "twin-0"
    assert usages(robot) == {ExtendedKeyUsageOID.CLIENT_AUTH}


def test_a_robot_id_is_read_only_from_one_well_formed_robot_uri() -> None:
    assert Peer("a").robot_id is None
    assert Peer("a", uris=("spiffe://other/robot/twin-0",)).robot_id is None
    assert Peer("a", uris=("spiffe://trisystem/robot/twin-0", "spiffe://trisystem/robot/twin-1")).robot_id is None
    assert Peer("a", uris=("spiffe://trisystem/robot/bad id",)).robot_id is None


@pytest.mark.parametrize(("with_ca", "argv", "message"), [
    (False, ["issue", "robot", "twin-0"], "no CA in"),
    (True, ["issue", "robot", "bad id!"], "must be 1-64 letters"),
    (True, ["issue", "server", "brain", "--ip", "gpu-box"], "--ip 'gpu-box' is not an IP address"),
    (True, ["issue", "robot", "twin-0", "--host", "robot-pc"], "a robot certificate has none"),
    (True, ["issue", "server", "brain", "--days", "0"], "days must be at least 1"),
])
def test_bad_requests_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str], with_ca: bool,
                                       argv: list[str], message: str) -> None:
    d = tmp_path / "certs"
    if with_ca:
        certs.init_ca(d)
    assert cli.main(["certs", *argv, "--dir", str(d)]) == 1
    assert message in capsys.readouterr().err


def test_init_refuses_to_replace_a_ca_unless_forced(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first = certs.init_ca(tmp_path)
    before = first.cert.read_bytes()
    assert cli.main(["certs", "init", "--dir", str(tmp_path)]) == 1
    assert "a CA already exists" in capsys.readouterr().err
    assert first.cert.read_bytes() == before
    assert cli.main(["certs", "init", "--dir", str(tmp_path), "--force"]) == 0
    assert first.cert.read_bytes() != before
