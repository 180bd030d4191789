"""A second agent with a robot id already connected is refused, and both sides say why; the refused agent backs off.

Real processes: the orchestrator (``trisystem orchestrator``) and two twin agents (``trisystem agent``) announcing
the same robot id; then the agent's link client in this process, which gets in once the first agent has gone.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path

import pytest

from robot_agent.link import AgentLinkClient, LinkConfig
from trisystem.launcher import StackConfig, free_ports, http_json, orchestrator_up
from trisystem.v1 import agent_pb2

ROBOT = "twin-0"
SILENCE_S = 2.0


def _until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@contextlib.contextmanager
def _process(argv: list[str], log: Path, env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


@pytest.fixture(scope="module")
def orchestrator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[StackConfig, Path, dict[str, str]]]:
    home = tmp_path_factory.mktemp("link-home")
    http, link = free_ports(2)
    env = dict(os.environ, TRISYSTEM_HOME=str(home), TRISYSTEM_TOKEN=secrets.token_urlsafe(24))
    config = StackConfig(http_port=http, link_port=link, home=home)
    argv = [sys.executable, "-m", "trisystem.cli", "orchestrator", "--http-port", str(http), "--link-port", str(link),
            "--link-silence", str(SILENCE_S)]
    with _process(argv, home / "orchestrator.log", env) as proc:
        _until(lambda: orchestrator_up(config) or proc.poll() is not None, 60, "the orchestrator")
        assert proc.poll() is None, (home / "orchestrator.log").read_text()
        yield config, home, env


def _agent(config: StackConfig, env: dict[str, str], log: Path) -> contextlib.AbstractContextManager:
    argv = [sys.executable, "-m", "trisystem.cli", "agent", "--robot", "twin", "--robot-id", ROBOT,
            "--orchestrator", f"{config.host}:{config.link_port}"]
    return _process(argv, log, env)


def _robots(config: StackConfig) -> dict[str, dict]:
    status, robots = http_json("GET", f"{config.http_url}/api/robots")
    assert status == 200, robots
    return {r["id"]: r for r in robots}


def _refusals_metric(config: StackConfig, robot: str) -> float:
    text = urllib.request.urlopen(f"{config.http_url}/metrics", timeout=5).read().decode()
    series = f'trisystem_link_refusals_total{{reason="duplicate_robot_id",robot="{robot}"}}'
    m = re.search(re.escape(series) + r" (\S+)", text)
    return float(m.group(1)) if m else 0.0


def _stamp(line: str) -> float:
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


def test_a_second_agent_with_a_connected_robot_id_is_refused_with_its_reason(orchestrator) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    config, home, env = orchestrator
    with _agent(config, env, home / "agent1.log") as first:
        _until(lambda: ROBOT in _robots(config), 60, "the first agent")
        connected_at = _robots(config)[ROBOT]["connected_at"]
        with _agent(config, env, home / "agent2.log") as second:
            _until(lambda: "refused" in (home / "agent2.log").read_text(), 60, "the second agent's refusal")
            time.sleep(8.0)
            assert second.poll() is None and first.poll() is None
        second_log = (home / "agent2.log").read_text()
        refusals = [s for s in second_log.splitlines() if "refused this agent" in s]
        # The agent says why, from the status the orchestrator gave it.
        assert f"ALREADY_EXISTS: robot id '{ROBOT}' is already connected" in refusals[0]
        assert "link lost" not in second_log  # it never counted as connected
        # Backoff: doubling from 0.2 s (jittered), not twice a second; 16 or more at the old rate.
        assert 3 <= len(refusals) <= 7, refusals
        gaps = [b - a for a, b in zip(map(_stamp, refusals), map(_stamp, refusals[1:]), strict=False)]
        assert gaps[-1] > 1.5 and gaps[-1] > 2 * gaps[0], gaps
        # The first agent kept its stream all along.
        assert "link lost" not in (home / "agent1.log").read_text()
        assert _robots(config)[ROBOT]["connected_at"] == connected_at
        # The orchestrator logged and counted each refusal, naming the robot id (one more than the agent logged
        # when the agent was stopped between a refusal and its log line).
        orchestrator_log = (home / "orchestrator.log").read_text()
        logged = orchestrator_log.count(f"(robot id '{ROBOT}'): robot id '{ROBOT}' is already connected")
        assert logged in (len(refusals), len(refusals) + 1)
        assert _refusals_metric(config, ROBOT) == logged

        # Once the first agent has gone, a refused agent gets in at its next try.
        client = AgentLinkClient(LinkConfig(target=f"{config.host}:{config.link_port}", refused_backoff_max_s=0.5),
                                 agent_pb2.AgentHello(robot_id=ROBOT, robot_kind="test"), lambda down: None)
        client.start()
        try:
            _until(lambda: client.refusal is not None, 10, "the client's refusal")
            assert client.refusal.code.name == "ALREADY_EXISTS" and not client.connected
            first.send_signal(signal.SIGTERM)
            assert first.wait(10) == 0
            _until(lambda: client.connected, 5, "the client to get in")
            assert client.refusal is None and _robots(config)[ROBOT]["kind"] == "test"
        finally:
            client.stop()


def test_a_silent_stream_is_replaced_by_a_new_agent_with_its_id(orchestrator) -> None:
    config, _, _ = orchestrator
    target = f"{config.host}:{config.link_port}"
    quiet = AgentLinkClient(LinkConfig(target=target), agent_pb2.AgentHello(robot_id="quiet-0", robot_kind="old"),
                            lambda down: None)  # sends its hello, then nothing
    newcomer = AgentLinkClient(LinkConfig(target=target, refused_backoff_max_s=0.5),
                               agent_pb2.AgentHello(robot_id="quiet-0", robot_kind="new"), lambda down: None)
    quiet.start()
    try:
        assert quiet.wait_connected(10)
        newcomer.start()
        _until(lambda: newcomer.refusal is not None, 5, "the newcomer's refusal while the stream is fresh")
        t0 = time.monotonic()
        assert newcomer.wait_connected(SILENCE_S + 5)
        assert time.monotonic() - t0 < SILENCE_S + 2
        assert _robots(config)["quiet-0"]["kind"] == "new"
    finally:
        quiet.stop()
        newcomer.stop()
