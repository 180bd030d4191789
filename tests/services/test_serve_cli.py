"""``trisystem serve`` as a subprocess: it comes up healthy and SIGTERM stops it within 1 s."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from service_doubles import observation

from trisystem import vocabulary
from trisystem.v1 import brain_pb2, brain_pb2_grpc, cerebellum_pb2_grpc, common_pb2, critic_pb2_grpc

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve(*args: str) -> subprocess.Popen[str]:
    """``trisystem serve ARGS`` (the console script when installed), with the test doubles importable."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT)])}
    script = Path(sys.executable).with_name("trisystem")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "trisystem.cli"]
    return subprocess.Popen([*command, "serve", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_serving(port: int, proc: subprocess.Popen[str], timeout: float = 60.0) -> None:
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[0]
        try:
            status = stub.Check(health_pb2.HealthCheckRequest(), timeout=0.5).status
            if status == health_pb2.HealthCheckResponse.SERVING:
                return
        except grpc.RpcError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"server on {port} not SERVING after {timeout} s")


def stop_within(proc: subprocess.Popen[str], sig: int, limit: float) -> float:
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    took = time.monotonic() - t0
    assert took < limit, f"stopped after {took:.2f} s"
    return took


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_server_within_one_second_with_a_call_in_flight(sig: int) -> None:
    port = free_port()
    proc = serve("brain", "--backend", "service_doubles:FirstSubtaskBrain", "--port", str(port),
                 "--metrics-port", "0", "--option", "delay=5")
    try:
        wait_serving(port, proc)
        stub = brain_pb2_grpc.BrainStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
        req = brain_pb2.PlanRequest(observation=observation(), instruction=vocabulary.load().instruction)
        in_flight = stub.Plan.future(req, timeout=10)
        time.sleep(0.3)  # the 5 s model call is now running on the worker thread
        stop_within(proc, sig, 1.0)
        assert proc.returncode == 0, proc.communicate()[0]
        with pytest.raises(grpc.RpcError):
            in_flight.result()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_unknown_backend_exits_2() -> None:
    proc = serve("critic", "--backend", "nonsense", "--port", "0")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "unknown backend 'nonsense'" in out


def test_failing_load_exits_1() -> None:
    proc = serve("brain", "--backend", "service_doubles:BrokenBrain", "--port", "0", "--metrics-port", "0")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "no weights here" in out


def test_bad_option_exits_2() -> None:
    proc = serve("brain", "--port", "0", "--option", "no-equals-sign")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "expected key=value" in out


def test_sigterm_during_warmup_stops_within_one_second() -> None:
    port = free_port()
    proc = serve("brain", "--backend", "service_doubles:FirstSubtaskBrain", "--port", str(port),
                 "--metrics-port", "0", "--option", "gated=true")  # warm-up never finishes
    try:
        stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None and time.monotonic() < deadline
            try:
                status = stub.Check(health_pb2.HealthCheckRequest(), timeout=0.5).status
                break
            except grpc.RpcError:
                time.sleep(0.1)
        assert status == health_pb2.HealthCheckResponse.NOT_SERVING
        stop_within(proc, signal.SIGTERM, 1.0)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_three_twin_servers_come_up_and_stop_on_sigterm() -> None:
    stubs = {"brain": brain_pb2_grpc.BrainStub, "cerebellum": cerebellum_pb2_grpc.CerebellumStub,
             "critic": critic_pb2_grpc.CriticStub}
    backends = {"brain": "oracle", "cerebellum": "scripted", "critic": "oracle"}
    ports = {name: (free_port(), free_port()) for name in stubs}
    procs = {name: serve(name, "--backend", backends[name], "--port", str(port), "--metrics-port", str(mport))
             for name, (port, mport) in ports.items()}
    try:
        for name, proc in procs.items():
            port, mport = ports[name]
            wait_serving(port, proc)
            card = stubs[name](grpc.insecure_channel(f"127.0.0.1:{port}")).Describe(common_pb2.DescribeRequest(),
                                                                                   timeout=5)
            assert (card.service, card.backend, card.reads_privileged) == (name, backends[name], True)
            metrics = urllib.request.urlopen(f"http://127.0.0.1:{mport}/metrics", timeout=5).read().decode()
            assert f'trisystem_model_seconds_count{{service="{name}"}}' in metrics
        for proc in procs.values():
            stop_within(proc, signal.SIGTERM, 1.0)
            assert proc.returncode == 0, proc.communicate()[0]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
