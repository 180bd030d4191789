"""Test doubles for the orchestrator: a toy world behind real model servers and a real gRPC agent.

The world is a few numbers in the proprio state, so Brain, Critic and agent agree without a twin:
``state[0]`` = a cup has fallen (1/0), ``state[1 + i]`` = actions executed so far for subtask ``i`` of the vocabulary
(large bowl, small bowl, cup, right the fallen cup). A subtask is done after ``DONE`` actions.

- ``WorldBrain``: the fallen-cup recovery if a cup is down, else the first unfinished subtask, else the terminal.
- ``WorldCritic``: ``<aci>`` while a cup is down (unless righting it), else V = actions / WORK - 1.
- ``ZeroCerebellum``: a chunk of zeros (the toy world only counts actions), optionally slow.
- ``FakeAgent``: dials AgentLink over real gRPC, executes its buffer at a fast tick like the real agent (a chunk of
  the current epoch replaces the buffer, Flush raises the epoch floor), logs every message down and every action
  executed with its epoch.

Importable as ``orch_doubles`` (pytest puts this folder on ``sys.path``).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from dataclasses import dataclass, field

import grpc
import grpc.aio
import numpy as np

from services.brain.backend import BrainBackend
from services.cerebellum.backend import CerebellumBackend
from services.common.backend import BackendOptions, Card
from services.critic.backend import CriticBackend
from trisystem import vocabulary
from trisystem.codec import image_to_proto, tensor_to_proto
from trisystem.observation import RobotObservation
from trisystem.progress import BINS, bin_to_value, value_to_bin
from trisystem.v1 import agent_pb2, agent_pb2_grpc, common_pb2
from trisystem.verdict import Verdict

VOCAB = vocabulary.load()
SUBTASKS = [s.text for s in VOCAB.subtasks]  # large bowl, small bowl, cup, right the fallen cup
RECOVERY = next(s.text for s in VOCAB.subtasks if s.recovery)
WORK = 30  # V = actions / WORK - 1
DONE = WORK - 1  # the first count with V > tau_succ (bin 97): the subtask is done in the world too
IMAGE = 16
CARD = dict(cameras=("cam_high",), image_size=IMAGE, state_dim=14, action_dim=14)


def _index(subtask: str) -> int:
    return SUBTASKS.index(VOCAB.base_of(subtask).text)


class WorldBrain(BrainBackend):
    """Plans from the toy world's state; records (memory, answer) of every call."""

    name = "world-brain"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.calls: list[tuple[str, str]] = []
        self.broken = threading.Event()  # set: every call fails (INTERNAL)

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def card(self) -> Card:
        return Card(backend=self.name, **CARD)  # type: ignore[arg-type]

    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        if self.broken.is_set():
            raise RuntimeError("brain double is broken")
        s = obs.state
        if s[0] > 0.5:
            answer = RECOVERY
        else:
            answer = next((g for i, g in enumerate(SUBTASKS[:3]) if s[1 + i] < DONE), VOCAB.terminal)
        self.calls.append((memory, answer))
        return answer


class WorldCritic(CriticBackend):
    """Progress from the toy world; ``frozen`` set: always V = -0.5 (a stuck policy); ``done`` set: always V = 0."""

    name = "world-critic"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.frozen = threading.Event()
        self.done = threading.Event()
        self.calls = 0

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def card(self) -> Card:
        return Card(backend=self.name, bins=BINS, **CARD)  # type: ignore[arg-type]

    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        self.calls += 1
        s = obs.state
        if s[0] > 0.5 and subtask != RECOVERY:
            return Verdict(kind="anomaly", text="<aci>")
        if self.done.is_set():
            return Verdict(kind="progress", text=str(BINS - 1), value=0.0, bin=BINS - 1)
        v = -0.5 if self.frozen.is_set() else min(0.0, max(-1.0, s[1 + _index(subtask)] / WORK - 1.0))
        b = value_to_bin(v)
        return Verdict(kind="progress", text=str(b), value=bin_to_value(b), bin=b)


@dataclass(frozen=True)
class ZeroOptions(BackendOptions):
    delay: float = 0.0
    first_delay: float | None = None  # None: as delay
    horizon: int = 8


class ZeroCerebellum(CerebellumBackend):
    """Chunks of zeros; ``delay`` seconds per call, ``first_delay`` for the first call only."""

    name = "zero-cerebellum"
    Options = ZeroOptions

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.delay = self.options.delay
        self.first_delay = self.delay if self.options.first_delay is None else self.options.first_delay
        self.horizon = self.options.horizon
        self.calls = 0
        self.subtasks: list[str] = []

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def card(self) -> Card:
        return Card(backend=self.name, horizon=self.horizon, **CARD)  # type: ignore[arg-type]

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        self.calls += 1
        self.subtasks.append(subtask)
        wait = self.first_delay if self.calls == 1 else self.delay
        if wait:
            time.sleep(wait)
        return np.zeros((horizon, 14), dtype=np.float32)


@dataclass
class FakeAgent:
    """A robot agent over real gRPC, executing one action per ``tick_s`` from its buffer."""

    address: str
    robot_id: str = "bot"
    tick_s: float = 0.005
    push_during: str | None = None  # knock a cup over while executing this subtask ...
    push_after: int = 10  # ... after this many of its actions
    down: list[agent_pb2.AgentDown] = field(default_factory=list)
    executed: list[tuple[int, str]] = field(default_factory=list)  # (epoch, subtask) per executed action
    resets: int = 0
    starts: int = 0
    stats_every: int = 20

    def __post_init__(self) -> None:
        self.counts = [0] * len(SUBTASKS)
        self.fallen = False
        self._pushed = False
        self._floor = 0
        self._chunk: list[tuple[int, str]] = []  # (epoch, subtask) per buffered action
        self._seq = 0
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._outbox: asyncio.Queue[agent_pb2.AgentUp] = asyncio.Queue()
        self._last_epoch = 0  # epoch of the last executed action (the floor right after an episode start)

    async def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def close(self) -> None:
        self._stop.set()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, grpc.aio.AioRpcError, asyncio.InvalidStateError):
                await self._task

    def state(self) -> np.ndarray:
        s = np.zeros(14, dtype=np.float32)
        s[0] = float(self.fallen)
        s[1:1 + len(self.counts)] = self.counts
        return s

    async def _run(self) -> None:
        async with grpc.aio.insecure_channel(self.address) as channel:
            call = agent_pb2_grpc.AgentLinkStub(channel).Connect()
            await call.write(agent_pb2.AgentUp(hello=agent_pb2.AgentHello(
                robot_id=self.robot_id, robot_kind="double", cameras=["cam_high"], state_dim=14, action_dim=14,
                control_hz=1.0 / self.tick_s)))
            reader = asyncio.create_task(self._read(call))
            try:
                await self._tick_loop(call)
            finally:
                reader.cancel()
                call.cancel()

    async def _read(self, call: grpc.aio.StreamStreamCall) -> None:
        async for msg in call:
            self.down.append(msg)
            kind = msg.WhichOneof("msg")
            if kind == "chunk":
                if msg.chunk.epoch >= self._floor:
                    self._floor = msg.chunk.epoch
                    n = msg.chunk.actions.shape[0]
                    self._chunk = [(int(msg.chunk.epoch), msg.chunk.subtask)] * int(n)
            elif kind == "flush":
                self._floor = max(self._floor, int(msg.flush.epoch))
            elif kind == "reset":
                self._floor = max(self._floor, int(msg.reset.epoch))
                self._chunk = []
                self.resets += 1
                self._report(agent_pb2.AgentReport.RESET_DONE, epoch=int(msg.reset.epoch))
            elif kind == "start":
                self._chunk = []
                self.counts = [0] * len(SUBTASKS)
                self.fallen = False
                self._pushed = False
                self.starts += 1
                self._last_epoch = self._floor
                self._report(agent_pb2.AgentReport.EPISODE_STARTED, detail=f"{msg.start.scenario} {msg.start.seed}")
            elif kind == "stop":
                self._chunk = []

    def _report(self, kind: int, **fields: object) -> None:
        self._outbox.put_nowait(agent_pb2.AgentUp(report=agent_pb2.AgentReport(kind=kind, **fields)))  # type: ignore

    async def _tick_loop(self, call: grpc.aio.StreamStreamCall) -> None:
        frame = np.full((IMAGE, IMAGE, 3), 127, dtype=np.uint8)
        tick = 0
        while not self._stop.is_set():
            tick += 1
            self._execute_one()
            while not self._outbox.empty():
                await call.write(self._outbox.get_nowait())
            if tick % self.stats_every == 0:
                await call.write(agent_pb2.AgentUp(report=agent_pb2.AgentReport(
                    kind=agent_pb2.AgentReport.CONTROL_STATS,
                    control=agent_pb2.ControlStats(periods=[self.tick_s] * self.stats_every, overruns=1))))
            self._seq += 1
            obs = common_pb2.Observation(robot_id=self.robot_id, seq=self._seq, capture_time=time.monotonic(),
                                         images=[image_to_proto("cam_high", frame)],
                                         state=tensor_to_proto(self.state()), actions_buffered=len(self._chunk),
                                         epoch_executing=self._last_epoch)
            await call.write(agent_pb2.AgentUp(observation=obs))
            await asyncio.sleep(self.tick_s)

    def _execute_one(self) -> None:
        while self._chunk and self._chunk[0][0] < self._floor:
            self._chunk.pop(0)  # flushed
        if not self._chunk:
            return
        epoch, subtask = self._chunk.pop(0)
        self._last_epoch = epoch
        self.executed.append((epoch, subtask))
        if subtask not in SUBTASKS and subtask not in VOCAB.all_texts:
            return  # the single-system instruction does nothing in this world
        i = _index(subtask)
        self.counts[i] += 1
        if subtask == RECOVERY and self.counts[i] >= DONE:
            self.fallen = False
        if (self.push_during == subtask and not self._pushed and self.counts[i] >= self.push_after):
            self.fallen = True
            self._pushed = True
