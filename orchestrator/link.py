"""One connected robot agent: its hello, its latest observation, and the queue of messages down to it."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable

from orchestrator.frames import frame_bytes
from orchestrator.metrics import FRAME_BYTES, OBSERVATIONS
from orchestrator.uplink import UplinkError
from trisystem.v1 import agent_pb2, common_pb2


class RobotLink:
    """The orchestrator's side of one ``AgentLink.Connect`` stream (docs/architecture.md, "Data flow").

    The stream's reader calls ``deliver_observation`` / ``deliver_report``; a running episode subscribes with
    ``on_observation`` / ``on_report``; ``send`` queues a message for the stream's writer.
    """

    def __init__(self, hello: agent_pb2.AgentHello, peer: str = "") -> None:
        if not hello.robot_id:
            raise ValueError("hello has an empty robot_id")
        self.hello = hello
        self.id = hello.robot_id
        self.peer = peer
        self.connected_at = time.time()
        self._heard = time.monotonic()  # when the agent last sent anything
        self._frames = OBSERVATIONS.labels(robot=self.id)  # looked up once: every frame counts
        self._frame_bytes = FRAME_BYTES.labels(robot=self.id, link="agent")
        self.latest: common_pb2.Observation | None = None
        # The highest plan epoch sent to or reported by this robot. The agent never lowers its epoch floor, so a
        # new episode (or a new connection of the same robot) must continue above it, never restart at 0.
        self.epoch = 0
        self.closed = asyncio.Event()
        self.error: UplinkError | None = None  # why the orchestrator ended the stream, if it did
        self.on_observation: Callable[[common_pb2.Observation], None] | None = None
        self.on_report: Callable[[agent_pb2.AgentReport], None] | None = None
        self._outbox: asyncio.Queue[agent_pb2.AgentDown | None] = asyncio.Queue()

    def send(self, message: agent_pb2.AgentDown) -> None:
        """Queue ``message`` for the agent (dropped silently once the link is closed)."""
        if not self.closed.is_set():
            kind = message.WhichOneof("msg")
            if kind in ("chunk", "flush", "reset"):
                self.epoch = max(self.epoch, int(getattr(message, kind).epoch))
            self._outbox.put_nowait(message)

    def deliver_observation(self, observation: common_pb2.Observation) -> None:
        """A new observation arrived: it becomes the latest."""
        self._heard = time.monotonic()
        self._frames.inc()
        self._frame_bytes.inc(frame_bytes(observation))
        self.latest = observation
        self.epoch = max(self.epoch, int(observation.epoch_executing))
        if self.on_observation is not None:
            self.on_observation(observation)

    def deliver_report(self, report: agent_pb2.AgentReport) -> None:
        """A report arrived from the agent."""
        self._heard = time.monotonic()
        self.epoch = max(self.epoch, int(report.epoch))
        if self.on_report is not None:
            self.on_report(report)

    def silent_for(self) -> float:
        """Seconds since the agent last sent anything (its hello, an observation or a report)."""
        return time.monotonic() - self._heard

    def close(self, error: UplinkError | None = None) -> None:
        """The stream ended (``error``: the orchestrator refused a message): wake the writer and anyone waiting on
        ``closed``."""
        if not self.closed.is_set():
            self.error = error
            self.closed.set()
            self._outbox.put_nowait(None)

    async def outgoing(self) -> AsyncIterator[agent_pb2.AgentDown]:
        """The messages to write down the stream, until ``close``."""
        while True:
            message = await self._outbox.get()
            if message is None:
                return
            yield message
