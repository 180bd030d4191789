"""``trisystem certs init|issue``: a private certificate authority and the certificates of the secured links
(``docker/README.md``, "Secured links"), made with the ``cryptography`` package.

    trisystem certs init  --dir certs                                   # certs/ca.pem, certs/ca.key
    trisystem certs issue server orchestrator --dir certs --host model-host --ip 192.0.2.2
    trisystem certs issue client operator --dir certs                   # a process that only dials
    trisystem certs issue robot twin-0 --dir certs                      # a robot agent: its id in the certificate

A robot certificate carries the robot id as the URI ``spiffe://trisystem/robot/<id>`` in its subject alternative
names (and as its common name); the orchestrator admits a robot only under that id (``trisystem.tls``). Server
certificates carry the DNS names and IP addresses clients dial, and serve as client certificates of the same
process. Keys are ECDSA P-256, written mode 0600.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from trisystem.tls import CA_FILE, ROBOT_ID_PATTERN, ROBOT_URI_PREFIX

CA_KEY = "ca.key"
KINDS = ("server", "client", "robot")
_NAME_PATTERN = r"[A-Za-z0-9_.\-]{1,64}"
LOOPBACK = (ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("::1"))


@dataclass(frozen=True)
class Issued:
    """Where a certificate and its key were written."""

    cert: Path
    key: Path


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _validity(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    if days < 1:
        raise ValueError(f"days must be at least 1, got {days}")
    now = datetime.datetime.now(datetime.UTC)
    # An hour of slack for hosts whose clocks disagree a little.
    return now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)


def init_ca(directory: Path, *, name: str = "trisystem CA", days: int = 3650, force: bool = False) -> Issued:
    """Create the CA (``ca.pem``, ``ca.key``) in ``directory``; ``FileExistsError`` unless ``force``."""
    directory.mkdir(parents=True, exist_ok=True)
    out = Issued(directory / CA_FILE, directory / CA_KEY)
    if not force and (out.cert.exists() or out.key.exists()):
        raise FileExistsError(f"a CA already exists in {directory} (pass --force to replace it and every "
                              "certificate it signed)")
    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    not_before, not_after = _validity(days)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_key(out.key, key)
    _write_cert(out.cert, cert)
    return out


def load_ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The CA of ``directory``; ``FileNotFoundError`` naming ``trisystem certs init`` when there is none."""
    cert_path, key_path = directory / CA_FILE, directory / CA_KEY
    if not cert_path.exists() or not key_path.exists():
        raise FileNotFoundError(f"no CA in {directory} ({CA_FILE} and {CA_KEY}); run `trisystem certs init --dir "
                                f"{directory}` first")
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{key_path}: expected the EC key `trisystem certs init` writes")
    return cert, key


def issue(directory: Path, kind: str, name: str, *, hosts: tuple[str, ...] = (), ips: tuple[str, ...] = (),
          days: int = 825, out: Path | None = None) -> Issued:
    """Sign a ``kind`` certificate ("server", "client" or "robot") called ``name`` with the CA in ``directory``.

    A server certificate's SANs are ``name``, ``hosts`` and ``localhost`` (DNS), ``ips`` and the loopback
    addresses; a robot certificate names the robot ``name``. Written to ``<out or directory>/<name>.pem`` and
    ``<name>.key``.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown certificate kind {kind!r}; choose from {', '.join(KINDS)}")
    pattern = ROBOT_ID_PATTERN if kind == "robot" else _NAME_PATTERN
    if not re.fullmatch(pattern, name):
        raise ValueError(f"{kind} name {name!r} must be 1-64 letters, digits, '_', '.' or '-'")
    if kind != "server" and (hosts or ips):
        raise ValueError(f"--host and --ip name the addresses a server is dialled at; a {kind} certificate has none")
    addresses = []
    for ip in ips:
        try:
            addresses.append(ipaddress.ip_address(ip))
        except ValueError as e:
            raise ValueError(f"--ip {ip!r} is not an IP address") from e
    ca_cert, ca_key = load_ca(directory)
    key = _new_key()
    not_before, not_after = _validity(days)
    sans: list[x509.GeneralName] = []
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if kind == "server":
        # Loopback too: the health probe beside a server dials it there. A server also acts as a client (the
        # orchestrator dials the model servers, a probe dials its own server) with the same certificate.
        sans += [x509.DNSName(h) for h in dict.fromkeys((name, *hosts, "localhost"))]
        sans += [x509.IPAddress(a) for a in dict.fromkeys((*addresses, *LOOPBACK))]
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    elif kind == "robot":
        sans.append(x509.UniformResourceIdentifier(ROBOT_URI_PREFIX + name))
    else:
        sans.append(x509.DNSName(name))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    target = out or directory
    target.mkdir(parents=True, exist_ok=True)
    issued = Issued(target / f"{name}.pem", target / f"{name}.key")
    _write_key(issued.key, key)
    _write_cert(issued.cert, cert)
    return issued


# ---- CLI ----------------------------------------------------------------------------------------------------


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Fill the parser of ``trisystem certs``."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    p = sub.add_parser("init", help="create the certificate authority (ca.pem, ca.key)")
    p.add_argument("--dir", type=Path, default=Path("certs"), help="where the CA goes (default ./certs)")
    p.add_argument("--name", default="trisystem CA", help="the CA's common name")
    p.add_argument("--days", type=int, default=3650, help="validity in days (default 3650)")
    p.add_argument("--force", action="store_true", help="replace an existing CA")
    p.set_defaults(func=_init)
    p = sub.add_parser("issue", help="sign a server, client or robot certificate with the CA")
    p.add_argument("kind", choices=KINDS, help="server: a gRPC or HTTPS server (also its client certificate); "
                   "client: a process that only dials, e.g. an operator's tool; robot: a robot agent (its robot id "
                   "goes into the certificate)")
    p.add_argument("name", help="the server's name (also a DNS SAN), the client's name, or the robot id")
    p.add_argument("--dir", type=Path, default=Path("certs"), help="the CA's directory (default ./certs)")
    p.add_argument("--host", action="append", default=[], help="a DNS name the server is dialled at (repeatable)")
    p.add_argument("--ip", action="append", default=[], help="an IP address the server is dialled at (repeatable)")
    p.add_argument("--days", type=int, default=825, help="validity in days (default 825)")
    p.add_argument("--out", type=Path, default=None, help="write <name>.pem and <name>.key here (default --dir)")
    p.set_defaults(func=_issue)


def _init(args: argparse.Namespace) -> int:
    try:
        issued = init_ca(args.dir, name=args.name, days=args.days, force=args.force)
    except (ValueError, OSError) as e:
        print(f"trisystem certs init: {e}", file=sys.stderr)
        return 1
    print(f"CA certificate {issued.cert}\nCA key         {issued.key} (keep it off the robots and servers)")
    return 0


def _issue(args: argparse.Namespace) -> int:
    try:
        issued = issue(args.dir, args.kind, args.name, hosts=tuple(args.host), ips=tuple(args.ip), days=args.days,
                       out=args.out)
    except (ValueError, OSError) as e:
        print(f"trisystem certs issue: {e}", file=sys.stderr)
        return 1
    print(f"{args.kind} certificate {issued.cert}\n{args.kind} key         {issued.key}")
    return 0
