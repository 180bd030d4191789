"""The whole runtime on loopback for the end-to-end tests: real model servers and orchestrator as subprocesses
(started by the launcher, on free ports), and the robot agent in this process driving the real twin, so the tests
can read its log of executed actions."""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from trisystem.launcher import Stack, StackConfig, free_ports, http_json, robot_connected
from trisystem.run import start_task, wait_task

ROBOT_ID = "itest-0"


@dataclass
class Runtime:
    """A running stack with its in-process agent."""

    stack: Stack
    config: StackConfig
    token: str
    agent: Any  # robot_agent.agent.Agent
    robot: Any

    def task(self, task_id: str) -> dict[str, Any]:
        status, task = http_json("GET", f"{self.config.http_url}/api/tasks/{task_id}")
        assert status == 200, task
        return task

    def start(self, scenario: str, mode: str = "tri", seed: int = 0, time_limit_s: float | None = None) -> str:
        return start_task(self.config, self.token, scenario=scenario, mode=mode, seed=seed,
                          time_limit_s=time_limit_s)

    def stop(self, task_id: str) -> dict[str, Any]:
        status, task = http_json("POST", f"{self.config.http_url}/api/tasks/{task_id}/stop", token=self.token)
        assert status == 200, task
        return wait_task(self.config, task_id, timeout_s=30)

    def run(self, scenario: str, mode: str = "tri", seed: int = 0, time_limit_s: float = 150.0) -> Episode:
        """Run one episode to its end; what the orchestrator and the agent recorded of it."""
        first_tick = len(self.agent.log.records())
        first_chunk = len(self.agent.chunks)
        task_id = self.start(scenario, mode, seed, time_limit_s)
        status = wait_task(self.config, task_id, timeout_s=time_limit_s + 60)
        run_dir = Path(status["run_dir"])
        deadline = time.monotonic() + 15
        while not (run_dir / "summary.json").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        summary = json.loads((run_dir / "summary.json").read_text())
        trace = [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines() if line.strip()]
        return Episode(status, summary, trace, run_dir, self.agent.log.records()[first_tick:],
                       list(self.agent.chunks)[first_chunk:])


@dataclass
class Episode:
    status: dict[str, Any]
    summary: dict[str, Any]
    trace: list[dict[str, Any]]
    run_dir: Path
    ticks: list[Any]  # robot_agent.agent.TickRecord of this episode
    chunks: list[Any]  # robot_agent.agent.ChunkRecord of this episode

    def of_type(self, kind: str) -> list[dict[str, Any]]:
        return [r for r in self.trace if r.get("type") == kind]

    @property
    def executed_epochs(self) -> list[int]:
        return [t.epoch for t in self.ticks if not t.held]


@contextmanager
def running_stack(home: Path, critic_backend: str | None, orchestrator_args: tuple[str, ...] = (), *,
                  cerebellum: tuple[str, tuple[str, ...]] | None = None, render: bool = True,
                  agent_metrics: bool = False) -> Iterator[Runtime]:
    """The stack with ``critic_backend`` (None: the launcher's default, the learned Critic when committed) and an
    in-process agent on the twin; ``orchestrator_args``: extra ``trisystem orchestrator`` options; ``cerebellum``:
    a backend and its ``key=value`` options instead of the default; ``render``: the twin renders its cameras (the
    oracle and scripted backends read none); ``agent_metrics``: the agent serves /metrics on a free port."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.link import LinkConfig
    from robot_agent.twin.env import TwinConfig
    from robot_agent.twin.robot import TwinRobot

    brain, cerebellum_port, critic, http, link = free_ports(5, with_metrics=3)
    backend, options = cerebellum if cerebellum is not None else (None, ())
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum_port,
                         critic_port=critic, critic_backend=critic_backend, cerebellum_backend=backend,
                         cerebellum_options=options, robot_id=ROBOT_ID, with_agent=False, home=home,
                         health_timeout_s=120, orchestrator_args=orchestrator_args)
    token = secrets.token_urlsafe(24)
    stack = Stack(config, token)
    stack.start()
    robot = agent = None
    try:
        stack.wait_ready()
        robot = TwinRobot(TwinConfig(render=render))
        agent = Agent(robot, AgentConfig(robot_id=ROBOT_ID, link=LinkConfig(target=f"{config.host}:{link}"),
                                         metrics_port=0 if agent_metrics else None))
        agent.start()
        deadline = time.monotonic() + 60
        while not robot_connected(config):
            assert time.monotonic() < deadline, "the agent did not connect to the orchestrator"
            time.sleep(0.2)
        yield Runtime(stack, config, token, agent, robot)
    finally:
        if agent is not None:
            agent.stop()
        if robot is not None:
            robot.close()
        stack.stop()


@pytest.fixture(scope="module")
def runtime(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runtime]:
    """The stack with the oracle Critic: tests of the runtime itself, independent of a learned model."""
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    with running_stack(tmp_path_factory.mktemp("home"), "oracle") as rt:
        yield rt


@pytest.fixture(scope="module")
def learned_runtime(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runtime]:
    """The stack as the launcher starts it by default: the committed learned Critic (florence2 backend)."""
    from trisystem.launcher import LEARNED_CRITIC

    assert LEARNED_CRITIC.is_dir(), f"the committed Critic checkpoint {LEARNED_CRITIC} is missing"
    with running_stack(tmp_path_factory.mktemp("home"), None) as rt:
        assert rt.config.critic()[0] == "florence2"
        yield rt
