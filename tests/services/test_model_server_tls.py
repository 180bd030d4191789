"""A model server behind its TLS gate on loopback: the orchestrator's real clients plan over mutual TLS, and a
plaintext client, one without a certificate and one with another CA's certificate are refused, each counted in
the server's ``trisystem_tls_refused_total{link=<service>,reason}``. The container health probe dials it over TLS."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from service_doubles import FirstSubtaskBrain, observation

from orchestrator.clients import Endpoints, ModelCallError, ModelClients
from services.common.testing import RunningServer, serve_in_thread
from trisystem import vocabulary
from trisystem.tls import ENV, TLSConfig

VOCAB = vocabulary.load()
HEALTHCHECK = Path(__file__).resolve().parents[2] / "docker" / "healthcheck.py"


@pytest.fixture(scope="module")
def brain(pki) -> Iterator[RunningServer]:
    with serve_in_thread("brain", FirstSubtaskBrain(), tls=pki.server("brain")) as srv:
        yield srv


def refused(srv: RunningServer, reason: str) -> float:
    value = srv.server.metrics.registry.get_sample_value("trisystem_tls_refused_total",
                                                         {"link": "brain", "reason": reason})
    return value or 0.0


def plan(srv: RunningServer, tls: TLSConfig | None) -> str:
    async def call() -> str:
        clients = ModelClients(Endpoints(brain=srv.address), tls=tls)
        try:
            answer = await clients.plan(observation(), VOCAB.instruction, "", robot="twin-0")
        finally:
            await clients.close()
        return answer.response.subtask

    return asyncio.run(call())


def test_the_orchestrator_plans_over_mutual_tls(brain, pki) -> None:
    assert plan(brain, pki.server("orchestrator")) == VOCAB.subtasks[0].text
    assert brain.server.card.backend == "first-subtask"


@pytest.mark.parametrize(("reason", "make_tls"), [
    ("plaintext", lambda pki: None),
    ("no_certificate", lambda pki: pki.anonymous()),
    ("untrusted_certificate", lambda pki: pki.foreign_robot()),
])
def test_clients_without_a_certificate_of_the_ca_are_refused(brain, pki, reason, make_tls) -> None:
    before = refused(brain, reason)
    with pytest.raises(ModelCallError) as failure:
        plan(brain, make_tls(pki))
    assert failure.value.code == grpc.StatusCode.UNAVAILABLE
    # The client may see the connection close a moment before the gate's handshake task counts it.
    deadline = time.monotonic() + 5
    while refused(brain, reason) == before and time.monotonic() < deadline:
        time.sleep(0.02)
    assert refused(brain, reason) == before + 1


def test_the_health_probe_dials_over_tls_with_the_services_own_certificate(brain, pki) -> None:
    own = pki.server("brain")
    env = {k: v for k, v in os.environ.items() if k not in ENV.values()}
    plain = subprocess.run([sys.executable, str(HEALTHCHECK), "grpc", brain.address, "--timeout", "2"], env=env,
                           capture_output=True, text=True, timeout=30)
    assert plain.returncode == 1, plain.stdout
    env.update({ENV["ca"]: str(own.ca), ENV["cert"]: str(own.cert), ENV["key"]: str(own.key)})
    secure = subprocess.run([sys.executable, str(HEALTHCHECK), "grpc", brain.address, "--timeout", "2"], env=env,
                            capture_output=True, text=True, timeout=30)
    assert secure.returncode == 0, secure.stdout
    assert secure.stdout.strip() == f"{brain.address}: SERVING"


def test_health_over_tls_reads_serving(brain, pki) -> None:
    with grpc.secure_channel(brain.address, pki.client("twin-0").channel_credentials()) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=2)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING  # any certificate the CA signed is admitted
