"""Container health probe for docker/compose.yaml: exit 0 when the service answers healthy, 1 otherwise.

    python /app/docker/healthcheck.py grpc 127.0.0.1:8711      # grpc.health.v1: overall status SERVING
    python /app/docker/healthcheck.py http http://127.0.0.1:8700/api/health   # HTTP 200

With ``TRISYSTEM_TLS_CA`` set (as the service's own TLS settings set it, see ``trisystem.tls``) a gRPC probe dials
over TLS, presenting ``TRISYSTEM_TLS_CERT`` / ``TRISYSTEM_TLS_KEY`` (the service's own certificate, which is valid
on loopback and as a client), and an https URL is verified against that CA.

Kept apart from the project's modules on purpose: it imports only grpc (or the standard library), so a probe every
few seconds stays cheap on a small machine.
"""

from __future__ import annotations

import argparse
import os
import ssl
import sys
import urllib.error
import urllib.request
from pathlib import Path


def _env_file(name: str) -> bytes | None:
    path = os.environ.get(name, "")
    return Path(path).read_bytes() if path else None


def grpc_serving(address: str, timeout_s: float) -> tuple[bool, str]:
    """Whether the gRPC server at ``address`` reports SERVING for the overall health ("" service)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    ca = _env_file("TRISYSTEM_TLS_CA")
    if ca is None:
        channel = grpc.insecure_channel(address)
    else:
        credentials = grpc.ssl_channel_credentials(ca, _env_file("TRISYSTEM_TLS_KEY"),
                                                   _env_file("TRISYSTEM_TLS_CERT"))
        channel = grpc.secure_channel(address, credentials)
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""),
                                                              timeout=timeout_s)
        except grpc.RpcError as e:
            return False, f"{address}: {e.code().name} {e.details() or ''}".strip()
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    return reply.status == health_pb2.HealthCheckResponse.SERVING, f"{address}: {status}"


def http_ok(url: str, timeout_s: float) -> tuple[bool, str]:
    """Whether ``url`` answers 200."""
    ca = os.environ.get("TRISYSTEM_TLS_CA")
    context = ssl.create_default_context(cafile=ca) if ca and url.startswith("https:") else None
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=context) as reply:
            return reply.status == 200, f"{url}: HTTP {reply.status}"
    except (urllib.error.URLError, OSError) as e:
        return False, f"{url}: {e}"


def main(argv: list[str] | None = None) -> int:
    """Parse ``KIND TARGET`` and probe once."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=("grpc", "http"))
    parser.add_argument("target", help="host:port for grpc, a URL for http")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds (default 2)")
    args = parser.parse_args(argv)
    if args.timeout <= 0:
        parser.error(f"--timeout must be positive, got {args.timeout}")
    probe = grpc_serving if args.kind == "grpc" else http_ok
    healthy, detail = probe(args.target, args.timeout)
    print(detail)
    return 0 if healthy else 1


if __name__ == "__main__":
    sys.exit(main())
