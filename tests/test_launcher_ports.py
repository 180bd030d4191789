"""The launcher's readiness probes and port choice, against what a retried connect can meet before a server binds."""

from __future__ import annotations

import socket
import threading

import pytest

from trisystem import defaults, launcher
from trisystem.launcher import _ephemeral_low, free_ports, http_json


def test_a_reply_that_is_not_http_counts_as_nothing_answering() -> None:
    """A connect that meets itself (TCP simultaneous open) reads back its own request line; the probe must say
    "not up yet", not raise BadStatusLine."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        port = server.getsockname()[1]

        def echo() -> None:
            conn, _ = server.accept()
            with conn:
                conn.sendall(conn.recv(4096))

        t = threading.Thread(target=echo, daemon=True)
        t.start()
        status, reason = http_json("GET", f"http://127.0.0.1:{port}/api/health", timeout=2.0)
        t.join(5)
    assert status == 0 and "GET /api/health" in str(reason)


def test_ports_and_their_metrics_ports_lie_below_the_kernels_outgoing_range(monkeypatch: pytest.MonkeyPatch) -> None:
    assert _ephemeral_low() > 1024  # read from the kernel (or Linux's default)
    monkeypatch.setattr(launcher, "_ephemeral_low", lambda: 25000)
    assert all(p + defaults.METRICS_OFFSET < 25000 for p in free_ports(20, with_metrics=20))
