"""Prometheus metrics of one model server, served over HTTP on their own port (docs/architecture.md, "Metrics").

Each server owns a ``CollectorRegistry`` so several servers can run in one process (tests) without their
metrics colliding.
"""

from __future__ import annotations

import socket
import threading
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, make_wsgi_app
from prometheus_client.exposition import ThreadingWSGIServer
from prometheus_client.gc_collector import GCCollector
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector

from trisystem.memory import HeapCollector

# The HTTP loop checks for shutdown this often (socketserver's 0.5 s default would eat half the stop budget).
_POLL_SECONDS = 0.05

# Server-side model time spans sub-millisecond oracles to second-long VLM calls.
MODEL_SECONDS_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)



class ServerMetrics:
    """``trisystem_model_seconds{service}``, ``trisystem_server_requests_total{service,method,code}``,
    ``trisystem_server_ready{service}``, ``trisystem_server_info{service,backend,checkpoint_sha256,
    reads_privileged}`` (1 for the backend serving, once loaded) and ``trisystem_tls_refused_total{link,reason}``
    (peers the TLS gate refused; ``link`` is the service), plus the process collectors and the heap's
    (``trisystem.memory.HeapCollector``)."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.registry = CollectorRegistry(auto_describe=True)
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)
        HeapCollector(self.registry)
        self.model_seconds = Histogram(
            "trisystem_model_seconds", "Server-side model time per request, seconds", ["service"],
            buckets=MODEL_SECONDS_BUCKETS, registry=self.registry).labels(service=service)
        self._requests = Counter(
            "trisystem_server_requests", "Model-server requests by method and gRPC status code",
            ["service", "method", "code"], registry=self.registry)
        self.ready = Gauge("trisystem_server_ready", "1 once the backend is loaded and warmed up, else 0",
                           ["service"], registry=self.registry).labels(service=service)
        self._info = Gauge("trisystem_server_info", "1 for the backend this server runs (labels from its model card)",
                           ["service", "backend", "checkpoint_sha256", "reads_privileged"], registry=self.registry)
        self._tls_refused = Counter("trisystem_tls_refused", "Peers refused on a secured link, by why",
                                    ["link", "reason"], registry=self.registry)
        self._http: WSGIServer | None = None

    def describe(self, backend: str, checkpoint_sha256: str, reads_privileged: bool) -> None:
        """Publish which backend serves (after it loaded): a dashboard tells a learned model from an oracle."""
        self._info.labels(service=self.service, backend=backend, checkpoint_sha256=checkpoint_sha256,
                          reads_privileged=str(reads_privileged).lower()).set(1)

    def count(self, method: str, code: str) -> None:
        """Count one finished request with its status code name ("OK", "INVALID_ARGUMENT", ...)."""
        self._requests.labels(service=self.service, method=method, code=code).inc()

    def tls_refused(self, reason: str) -> None:
        """Count one peer the TLS gate refused ("plaintext", "no_certificate", ...)."""
        self._tls_refused.labels(link=self.service, reason=reason).inc()

    def start_http(self, host: str, port: int) -> int:
        """Serve ``/metrics`` on ``host:port`` (0 picks a free port) from a daemon thread; returns the port."""
        server_class = _Server6 if ":" in host else ThreadingWSGIServer
        httpd = make_server(host, port, make_wsgi_app(self.registry), server_class, handler_class=_QuietHandler)
        threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": _POLL_SECONDS},
                         name=f"{self.service}-metrics", daemon=True).start()
        self._http = httpd
        return int(httpd.server_address[1])

    def stop_http(self) -> None:
        """Stop the HTTP endpoint (idempotent)."""
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None


class _QuietHandler(WSGIRequestHandler):
    """No access log line per scrape."""

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        pass


class _Server6(ThreadingWSGIServer):
    address_family = socket.AF_INET6
