"""``trisystem up`` starts the five processes, waits for health, and stops them all on SIGTERM; with ``--tls-dir``
every gRPC link is mutual TLS and a plaintext client is refused."""

from __future__ import annotations

import contextlib
import os
import queue
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from trisystem.launcher import (
    Stack,
    StackConfig,
    StackError,
    free_ports,
    grpc_serving,
    orchestrator_up,
    robot_connected,
)


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _up(home: Path, robot_id: str, *extra: str) -> tuple[subprocess.Popen[str], list[str], StackConfig]:
    """``trisystem up`` on free ports until it prints the control panel's address: the process, its lines, and
    its configuration."""
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    env = dict(os.environ, TRISYSTEM_HOME=str(home), TRISYSTEM_TOKEN=secrets.token_urlsafe(24))
    argv = [sys.executable, "-m", "trisystem.cli", "up", "--critic-backend", "oracle", "--robot-id", robot_id,
            "--brain-port", str(brain), "--cerebellum-port", str(cerebellum), "--critic-port", str(critic),
            "--http-port", str(http), "--link-port", str(link), *extra]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = _lines(proc)
    seen: list[str] = []
    deadline = time.monotonic() + 150
    while not any("control panel" in s for s in seen):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("trisystem up never got ready:\n" + "".join(seen))
        with contextlib.suppress(queue.Empty):
            seen.append(lines.get(timeout=1))
    return proc, seen, StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                                   critic_port=critic, robot_id=robot_id)


def test_up_serves_until_sigterm(tmp_path: Path) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    proc, seen, config = _up(tmp_path, "up-0")
    try:
        pids = [int(m.group(1)) for s in seen if (m := re.search(r"pid (\d+)", s))]
        assert len(pids) == 5
        assert any("gRPC links: plaintext (loopback only)" in s for s in seen)
        assert orchestrator_up(config) and robot_connected(config)
        ports = (config.brain_port, config.cerebellum_port, config.critic_port)
        assert all(grpc_serving(f"127.0.0.1:{p}") for p in ports)
        assert (tmp_path / "runs" / "stack" / "orchestrator.log").exists()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert time.monotonic() - t0 < 8.0
        assert not [p for p in pids if _alive(p)]
        assert not orchestrator_up(config)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_up_with_a_certificate_directory_secures_every_link(tmp_path: Path, pki) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    proc, seen, config = _up(tmp_path, "twin-0", "--tls-dir", str(pki.dir))
    try:
        assert any(f"gRPC links: mutual TLS ({pki.dir})" in s for s in seen)
        assert robot_connected(config, "twin-0")  # the agent dialled with twin-0's certificate
        brain = f"127.0.0.1:{config.brain_port}"
        assert grpc_serving(brain, tls=pki.client("operator"))
        assert not grpc_serving(brain) and not grpc_serving(brain, tls=pki.anonymous())
        metrics = f"http://127.0.0.1:{config.brain_port + 1000}/metrics"
        counted = [f'trisystem_tls_refused_total{{link="brain",reason="{reason}"}} 1.0'
                   for reason in ("plaintext", "no_certificate")]
        deadline = time.monotonic() + 5  # the probe may see the connection close before the server counts it
        while not all(c in (text := urllib.request.urlopen(metrics, timeout=2).read().decode()) for c in counted):
            assert time.monotonic() < deadline, text
            time.sleep(0.1)
        assert "(plaintext)" in (tmp_path / "runs" / "stack" / "brain.log").read_text()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0


def test_missing_certificates_are_named_with_the_commands_that_make_them(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                         critic_port=critic, home=tmp_path, tls_dir=certs)
    with pytest.raises(StackError) as refused:
        Stack(config, "t" * 32).start()
    for command in ("trisystem certs init --dir", "trisystem certs issue server brain --dir",
                    "trisystem certs issue robot twin-0 --dir"):
        assert command in str(refused.value)


def test_no_chosen_port_is_another_ones_metrics_port(monkeypatch: pytest.MonkeyPatch) -> None:
    """The draw offers metrics ports (a model port + 1000) as later ports; they must be skipped."""
    draws = iter([30000, 31000, 30500, 31500, 32000, 33000, 34000, 35000])

    class Draws:
        def randrange(self, start: int, stop: int) -> int:
            return next(draws)

    monkeypatch.setattr("trisystem.launcher.random.Random", Draws)
    monkeypatch.setattr("trisystem.launcher.port_free", lambda host, port: True)
    ports = free_ports(5, with_metrics=3)
    metrics = {p + 1000 for p in ports[:3]}
    assert len(set(ports)) == 5 and metrics.isdisjoint(ports), ports
