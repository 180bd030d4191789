"""The TLS settings of the gRPC links, in one place for every process (``docker/README.md``, "Secured links").

``TLSConfig`` is what a process is given: the CA that signs its peers, its own certificate and key, and (for a
server) whether peers must present a certificate the CA signed (mutual TLS). Clients dial with
``channel_credentials()`` (gRPC's own TLS); servers put a ``trisystem.tls_gate.TLSGate`` in front of their gRPC
port, which terminates TLS with ``server_context()`` so that every refused peer is logged and counted.

``None`` instead of a ``TLSConfig`` is plaintext: the default of ``trisystem up`` and ``make demo``, for loopback
only. A robot's identity under mutual TLS is the URI ``spiffe://trisystem/robot/<id>`` in its certificate's subject
alternative names (``trisystem certs issue robot <id>``); ``Peer.robot_id`` reads it.
"""

from __future__ import annotations

import argparse
import os
import re
import ssl
from dataclasses import dataclass
from pathlib import Path

import grpc

CA_FILE = "ca.pem"  # in a certificate directory (``trisystem certs``): the CA, and <name>.pem / <name>.key
ROBOT_URI_PREFIX = "spiffe://trisystem/robot/"
ROBOT_ID_PATTERN = r"[A-Za-z0-9_.\-]{1,64}"
# The environment variables behind the --tls-* flags (compose sets them; flags win).
ENV = {"ca": "TRISYSTEM_TLS_CA", "cert": "TRISYSTEM_TLS_CERT", "key": "TRISYSTEM_TLS_KEY",
       "mutual": "TRISYSTEM_TLS_MUTUAL"}
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("", "0", "false", "no", "off")


@dataclass(frozen=True)
class TLSConfig:
    """TLS of one process's gRPC links. ``ca``: the CA that signed the peers (PEM); ``cert`` / ``key``: this
    process's certificate chain and private key (a server needs them; a client presents them to a mutual-TLS
    server); ``mutual``: a server refuses peers without a certificate the CA signed."""

    ca: Path
    cert: Path | None = None
    key: Path | None = None
    mutual: bool = False

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ValueError("TLS: --tls-cert and --tls-key go together (a certificate needs its key)")

    @classmethod
    def in_directory(cls, directory: Path, name: str, *, mutual: bool = False) -> TLSConfig:
        """The CA and the certificate called ``name`` of a ``trisystem certs`` directory."""
        return cls(ca=directory / CA_FILE, cert=directory / f"{name}.pem", key=directory / f"{name}.key",
                   mutual=mutual)

    def flags(self) -> list[str]:
        """The command-line flags (``add_arguments``) that give a process this configuration."""
        args = ["--tls-ca", str(self.ca)]
        if self.cert is not None and self.key is not None:
            args += ["--tls-cert", str(self.cert), "--tls-key", str(self.key)]
        return [*args, "--tls-mutual"] if self.mutual else args

    def check(self, *, server: bool) -> None:
        """Load every file once so a bad path or PEM fails at start-up, naming the file; ``ValueError``."""
        if server and self.cert is None:
            raise ValueError("TLS: a server needs its certificate and key (--tls-cert, --tls-key)")
        if server:
            self.server_context()
        else:
            self._client_context()

    def server_context(self) -> ssl.SSLContext:
        """The server side of the TLS handshake: HTTP/2 by ALPN, and with ``mutual`` a client certificate the CA
        signed is required."""
        if self.cert is None or self.key is None:
            raise ValueError("TLS: a server needs its certificate and key (--tls-cert, --tls-key)")
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=_existing(self.ca, "CA certificate"))
        _load_chain(context, self.cert, self.key)
        context.verify_mode = ssl.CERT_REQUIRED if self.mutual else ssl.CERT_NONE
        context.set_alpn_protocols(["h2"])
        return context

    def channel_credentials(self) -> grpc.ChannelCredentials:
        """gRPC client credentials: trust the CA, present this process's certificate when it has one."""
        chain = key = None
        if self.cert is not None and self.key is not None:
            chain = _read(self.cert, "certificate")
            key = _read(self.key, "private key")
        return grpc.ssl_channel_credentials(root_certificates=_read(self.ca, "CA certificate"), private_key=key,
                                            certificate_chain=chain)

    def _client_context(self) -> ssl.SSLContext:
        context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=_existing(self.ca, "CA certificate"))
        if self.cert is not None and self.key is not None:
            _load_chain(context, self.cert, self.key)
        return context


@dataclass(frozen=True)
class Peer:
    """Who is on the other end of a TLS connection: its address and, under mutual TLS, its certificate's names."""

    address: str
    uris: tuple[str, ...] = ()
    common_name: str = ""

    @property
    def robot_id(self) -> str | None:
        """The robot id its certificate carries (``spiffe://trisystem/robot/<id>``), or None."""
        ids = [u[len(ROBOT_URI_PREFIX):] for u in self.uris if u.startswith(ROBOT_URI_PREFIX)]
        return ids[0] if len(ids) == 1 and re.fullmatch(ROBOT_ID_PATTERN, ids[0]) else None


def _existing(path: Path, what: str) -> str:
    if not path.is_file():
        raise ValueError(f"TLS {what} not found: {path}")
    return str(path)


def _read(path: Path, what: str) -> bytes:
    return Path(_existing(path, what)).read_bytes()


def _load_chain(context: ssl.SSLContext, cert: Path, key: Path) -> None:
    try:
        context.load_cert_chain(_existing(cert, "certificate"), _existing(key, "private key"))
    except ssl.SSLError as e:
        raise ValueError(f"TLS: cannot use certificate {cert} with key {key}: {e.reason or e}") from e


# ---- command line -------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser, *, server: bool) -> None:
    """The ``--tls-*`` flags (defaults from ``TRISYSTEM_TLS_*``); ``server`` adds ``--tls-mutual``."""
    group = parser.add_argument_group("TLS (plaintext when --tls-ca is not given; plaintext is for loopback only)")
    group.add_argument("--tls-ca", type=Path, default=env_path(ENV["ca"]),
                       help=f"CA certificate that signs the peers (PEM); turns TLS on (${ENV['ca']})")
    group.add_argument("--tls-cert", type=Path, default=env_path(ENV["cert"]),
                       help=f"this process's certificate (${ENV['cert']})")
    group.add_argument("--tls-key", type=Path, default=env_path(ENV["key"]), help=f"its private key (${ENV['key']})")
    if server:
        group.add_argument("--tls-mutual", action=argparse.BooleanOptionalAction, default=None,
                           help=f"require client certificates signed by the CA (${ENV['mutual']}; default off)")


def from_args(args: argparse.Namespace, *, server: bool) -> TLSConfig | None:
    """The ``TLSConfig`` of ``add_arguments``' flags, checked (``ValueError``); None when TLS is off."""
    mutual = False
    if server:
        mutual = _env_mutual() if args.tls_mutual is None else args.tls_mutual
    if args.tls_ca is None:
        if args.tls_cert is not None or args.tls_key is not None or mutual:
            raise ValueError("TLS: --tls-cert, --tls-key and --tls-mutual need --tls-ca (the CA that signs the peers)")
        return None
    config = TLSConfig(ca=args.tls_ca, cert=args.tls_cert, key=args.tls_key, mutual=mutual)
    config.check(server=server)
    return config


def env_path(variable: str) -> Path | None:
    """The path in environment variable ``variable``, or None when it is unset or empty."""
    value = os.environ.get(variable, "")
    return Path(value) if value else None


def describe(config: TLSConfig | None) -> str:
    """How a link is secured, for start-up lines: "plaintext", "TLS" or "mutual TLS"."""
    if config is None:
        return "plaintext"
    return "mutual TLS" if config.mutual else "TLS"


def _env_mutual() -> bool:
    value = os.environ.get(ENV["mutual"], "").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ValueError(f"${ENV['mutual']}={value!r}: expected 1/0, true/false, yes/no or on/off")
