"""The agent link over TLS: a real orchestrator and the real agent link client on loopback.

With mutual TLS a robot connects only with a certificate the CA signed that names the robot id it announces; a
plaintext agent, one without a certificate, one with another CA's certificate, one with another robot's certificate
and one with a certificate that names no robot are refused, each with a warning naming the reason and a count in
``trisystem_tls_refused_total{link="agent",reason}``. The panel serves HTTPS with the bearer token as over HTTP.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import ssl
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from orchestrator.metrics import REGISTRY
from orchestrator.service import Orchestrator, OrchestratorConfig
from robot_agent.link import AgentLinkClient, LinkConfig
from trisystem.launcher import free_ports
from trisystem.tls import TLSConfig
from trisystem.v1 import agent_pb2

WAIT_S = 15.0  # every wait below polls at most this long
HEALTHCHECK = Path(__file__).resolve().parents[2] / "docker" / "healthcheck.py"


class OrchestratorThread:
    """An ``Orchestrator`` serving the agent link on a free loopback port, on its own event-loop thread."""

    def __init__(self, config: OrchestratorConfig) -> None:
        self.orch = Orchestrator(config)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self.port = asyncio.run_coroutine_threadsafe(self.orch.start("127.0.0.1", 0), self._loop).result(10)

    def robots(self) -> list[str]:
        return asyncio.run_coroutine_threadsafe(self._robots(), self._loop).result(5)

    async def _robots(self) -> list[str]:
        return [r.id for r in self.orch.robots()]

    def close(self) -> None:
        asyncio.run_coroutine_threadsafe(self.orch.shutdown(0.5), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)


@pytest.fixture(scope="module")
def orch(pki) -> Iterator[OrchestratorThread]:
    server = OrchestratorThread(OrchestratorConfig(tls=pki.server("orchestrator"), reports=False))
    yield server
    server.close()


def refused(reason: str) -> float:
    return REGISTRY.get_sample_value("trisystem_tls_refused_total", {"link": "agent", "reason": reason}) or 0.0


def wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"not within {WAIT_S:.0f} s: {what}"
        time.sleep(0.05)


def agent(orch: OrchestratorThread, robot_id: str, tls: TLSConfig | None) -> AgentLinkClient:
    hello = agent_pb2.AgentHello(robot_id=robot_id, robot_kind="test", cameras=["cam_high"], state_dim=14,
                                 action_dim=14, control_hz=20.0)
    client = AgentLinkClient(LinkConfig(target=f"127.0.0.1:{orch.port}", tls=tls, backoff_initial_s=0.1,
                                        connect_timeout_s=0.5),
                             hello, on_message=lambda down: None)
    client.start()
    return client


def test_a_robot_with_its_own_certificate_connects(orch, pki) -> None:
    client = agent(orch, "twin-0", pki.client("twin-0"))
    try:
        wait_for(lambda: "twin-0" in orch.robots(), "twin-0 listed as connected")
        (info,) = [r for r in orch.orch.robots() if r.id == "twin-0"]
        assert info.peer.startswith("127.0.0.1:")  # the agent's own address, not the gate's private socket
    finally:
        client.stop()
    wait_for(lambda: "twin-0" not in orch.robots(), "twin-0 gone after the agent stopped")


@pytest.mark.parametrize(("reason", "make_tls"), [
    ("plaintext", lambda pki: None),
    ("no_certificate", lambda pki: pki.anonymous()),
    ("untrusted_certificate", lambda pki: pki.foreign_robot()),
    ("robot_id_mismatch", lambda pki: pki.client("twin-9")),
    ("no_robot_identity", lambda pki: pki.client("operator")),
])
def test_agents_without_the_right_certificate_are_refused(orch, pki, caplog, reason, make_tls) -> None:
    caplog.set_level(logging.WARNING)
    before = refused(reason)
    client = agent(orch, "twin-0", make_tls(pki))
    try:
        wait_for(lambda: refused(reason) > before, f"a {reason} refusal counted")
    finally:
        client.stop()
    assert "twin-0" not in orch.robots()
    lines = [r.getMessage() for r in caplog.records if r.name == "trisystem.tls"]
    assert any("agent link refused 127.0.0.1:" in line and f"({reason})" in line for line in lines), lines


def test_the_agent_is_told_why_its_robot_id_was_refused(orch, pki, caplog) -> None:
    caplog.set_level(logging.WARNING)
    client = agent(orch, "twin-0", pki.client("twin-9"))
    try:
        wait_for(lambda: any("PERMISSION_DENIED" in r.getMessage() for r in caplog.records
                             if r.name == "robot_agent.link"), "the agent logging its refusal")
    finally:
        client.stop()
    (line, *_) = [r.getMessage() for r in caplog.records if "PERMISSION_DENIED" in r.getMessage()]
    assert "announced robot 'twin-0'" in line and "certificate is robot 'twin-9'" in line


def test_one_way_tls_admits_any_robot_id(pki) -> None:
    server = OrchestratorThread(OrchestratorConfig(tls=pki.server("orchestrator", mutual=False), reports=False))
    client = agent(server, "twin-5", pki.anonymous())
    try:
        wait_for(lambda: "twin-5" in server.robots(), "twin-5 connected without a certificate")
    finally:
        client.stop()
        server.close()


def _get(url: str, context: ssl.SSLContext | None = None, **kwargs) -> tuple[int, bytes]:
    request = urllib.request.Request(url, **kwargs)
    try:
        with urllib.request.urlopen(request, timeout=2, context=context) as reply:
            return reply.status, reply.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_the_panel_serves_https_with_the_bearer_token(pki, tmp_path: Path) -> None:
    http_port, link_port = free_ports(2)
    token = "t" * 32
    env = {**os.environ, "TRISYSTEM_HOME": str(tmp_path), "TRISYSTEM_TOKEN": token}
    cert = pki.server("orchestrator")
    proc = subprocess.Popen([sys.executable, "-m", "trisystem.cli", "orchestrator", "--http-port", str(http_port),
                             "--link-port", str(link_port), "--https-cert", str(cert.cert), "--https-key",
                             str(cert.key), "--log-level", "warning"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    context = ssl.create_default_context(cafile=str(cert.ca))
    url = f"https://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                status, body = _get(f"{url}/api/health", context)
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()  # type: ignore[union-attr]
                time.sleep(0.2)
        assert status == 200 and json.loads(body)["link_port"] == link_port
        with pytest.raises(OSError):  # no plaintext HTTP beside HTTPS
            _get(f"http://127.0.0.1:{http_port}/api/health")
        task = json.dumps({"robot": "twin-0", "scenario": "fallen"}).encode()
        headers = {"Content-Type": "application/json"}
        assert _get(f"{url}/api/tasks", context, data=task, headers=headers, method="POST")[0] == 401
        status, body = _get(f"{url}/api/tasks", context, data=task, method="POST",
                            headers={**headers, "Authorization": f"Bearer {token}"})
        assert status == 404 and b"not connected" in body  # authorised; no robot is connected
        probe = subprocess.run([sys.executable, str(HEALTHCHECK), "http", f"{url}/api/health"], capture_output=True,
                               text=True, timeout=30, env={**env, "TRISYSTEM_TLS_CA": str(cert.ca)})
        assert probe.returncode == 0, probe.stdout  # the container probe verifies the panel against the CA
    finally:
        proc.terminate()
        proc.wait(10)
