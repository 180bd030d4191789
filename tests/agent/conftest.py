"""Fixtures for the agent tests: a kinematic robot and a real grpc.aio AgentLink server driven by the test."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from robot_agent.robot import Robot, RobotSpec
from trisystem import defaults
from trisystem.observation import RobotObservation
from trisystem.v1 import agent_pb2, agent_pb2_grpc

N = 14


def kinematic_spec() -> RobotSpec:
    """Joints in [-2, 2] rad, grippers in [0, 1], 2 rad/s (0.1 per 50 ms tick)."""
    lower = np.full(N, -2.0)
    upper = np.full(N, 2.0)
    lower[[6, 13]] = 0.0
    upper[[6, 13]] = 1.0
    return RobotSpec(joint_names=tuple(f"j{i}" for i in range(N)), lower=lower, upper=upper,
                     home=np.zeros(N), max_speed=np.full(N, 2.0))


class KinematicRobot(Robot):
    """A robot whose joints reach every command at once, with tiny camera frames; records what it was told."""

    def __init__(self, apply_cost_s: float = 0.0, observe_cost_s: float = 0.0) -> None:
        self.spec = kinematic_spec()
        self._lock = threading.Lock()
        self._q = np.zeros(N, dtype=np.float32)
        self.applied: list[np.ndarray] = []
        self.resets = 0
        self.episodes: list[tuple[str, int]] = []
        self.apply_cost_s = apply_cost_s
        self.observe_cost_s = observe_cost_s

    def observe(self) -> RobotObservation:
        if self.observe_cost_s:
            time.sleep(self.observe_cost_s)  # a slow camera; it must not slow the execute loop
        with self._lock:
            q = self._q.copy()
        images = {c: np.full((8, 8, 3), i, dtype=np.uint8) for i, c in enumerate(self.spec.cameras)}
        return RobotObservation(images=images, state=q)

    def apply_action(self, action: np.ndarray) -> None:
        if self.apply_cost_s:
            time.sleep(self.apply_cost_s)
        with self._lock:
            self._q = np.asarray(action, dtype=np.float32).copy()
            self.applied.append(self._q.copy())

    def reset_to_home(self) -> None:
        with self._lock:
            self._q = self.spec.home.astype(np.float32)
            self.resets += 1

    def start_episode(self, scenario: str, seed: int) -> None:
        if scenario == "nowhere":
            raise ValueError("unknown scenario 'nowhere'")
        with self._lock:
            self.episodes.append((scenario, seed))

    def close(self) -> None:
        pass

    def applied_since(self, n: int) -> list[np.ndarray]:
        with self._lock:
            return self.applied[n:]


class LinkServer:
    """A real ``AgentLink`` grpc.aio server on loopback, on its own event-loop thread.

    It records every ``AgentUp`` and lets the test push ``AgentDown`` messages into the open stream.
    """

    def __init__(self, port: int = 0) -> None:
        self.port = port
        self.ups: list[agent_pb2.AgentUp] = []
        self.streams = 0
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._queue: asyncio.Queue | None = None
        self._server: grpc.aio.Server | None = None
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self.start()

    def start(self) -> None:
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(5)

    async def _start(self) -> None:
        server = grpc.aio.server(options=[("grpc.max_receive_message_length", 16 << 20)])
        agent_pb2_grpc.add_AgentLinkServicer_to_server(_Servicer(self), server)
        self.port = server.add_insecure_port(f"127.0.0.1:{self.port}")
        await server.start()
        self._server = server

    def kill(self) -> None:
        """Stop the server at once, breaking the stream (the orchestrator died)."""
        asyncio.run_coroutine_threadsafe(self._server.stop(0), self._loop).result(5)

    def close(self) -> None:
        self.kill()
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def push(self, down: agent_pb2.AgentDown) -> None:
        """Send a message down the current stream."""
        assert self._queue is not None, "no agent connected"
        self._loop.call_soon_threadsafe(self._queue.put_nowait, down)

    def of_kind(self, kind: str) -> list:
        with self._lock:
            return [getattr(u, kind) for u in self.ups if u.WhichOneof("msg") == kind]

    def reports(self, kind: int) -> list[agent_pb2.AgentReport]:
        return [r for r in self.of_kind("report") if r.kind == kind]

    def latest_observation(self):
        obs = self.of_kind("observation")
        return obs[-1] if obs else None


class _Servicer(agent_pb2_grpc.AgentLinkServicer):
    def __init__(self, owner: LinkServer) -> None:
        self.owner = owner

    async def Connect(self, request_iterator, context):
        await context.send_initial_metadata((defaults.LINK_ACCEPTED_HEADER,))  # accepts every hello
        owner = self.owner
        queue: asyncio.Queue = asyncio.Queue()
        owner._queue = queue
        with owner._lock:
            owner.streams += 1

        async def read() -> None:
            async for up in request_iterator:
                with owner._lock:
                    owner.ups.append(up)

        reader = asyncio.get_running_loop().create_task(read())
        try:
            while True:
                yield await queue.get()
        finally:
            reader.cancel()


@pytest.fixture
def link_server() -> Iterator[LinkServer]:
    server = LinkServer()
    yield server
    server.close()


@pytest.fixture
def robot() -> KinematicRobot:
    return KinematicRobot()


@pytest.fixture
def kinematic_robot() -> type[KinematicRobot]:
    """The robot class, for tests that need one with slow cameras or slow actuation."""
    return KinematicRobot
