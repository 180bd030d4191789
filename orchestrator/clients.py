"""Async clients of the three model servers: Brain.Plan, Cerebellum.Act, Critic.Evaluate.

Every RPC carries a deadline; its latency is measured on the monotonic clock and recorded client-side in
``trisystem_rpc_seconds{robot,service,method}``. A failed call raises ``ModelCallError`` saying whether retrying can
help (the server is down or slow) or not (it rejected the request).

Each request carries only the frames of the cameras the server's ``Describe`` card names (``orchestrator.frames``),
asked once per server and again after a call failed in a way that a restart explains (the server may come back with
another backend). Until a card is known every frame is sent, which every server accepts.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import grpc
import grpc.aio

from orchestrator.frames import frame_bytes, only_cameras
from orchestrator.metrics import FRAME_BYTES, RPC_SECONDS
from trisystem import defaults
from trisystem.tls import TLSConfig
from trisystem.v1 import (
    brain_pb2,
    brain_pb2_grpc,
    cerebellum_pb2,
    cerebellum_pb2_grpc,
    common_pb2,
    critic_pb2,
    critic_pb2_grpc,
)

MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # three raw 224² frames are ≈450 kB; leave room for bigger cameras
CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    # Reconnect quickly once a restarted server is back (the default backoff grows to minutes).
    ("grpc.initial_reconnect_backoff_ms", 200),
    ("grpc.max_reconnect_backoff_ms", 2000),
]
# Codes after which the same request cannot succeed: the episode fails instead of retrying.
FATAL_CODES = frozenset({grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNIMPLEMENTED, grpc.StatusCode.NOT_FOUND,
                         grpc.StatusCode.PERMISSION_DENIED, grpc.StatusCode.UNAUTHENTICATED,
                         grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.OUT_OF_RANGE})

R = TypeVar("R")


@dataclass(frozen=True)
class Endpoints:
    """Where the model servers listen (docs/architecture.md, "Processes and ports")."""

    brain: str = defaults.address(defaults.BRAIN_PORT)
    cerebellum: str = defaults.address(defaults.CEREBELLUM_PORT)
    critic: str = defaults.address(defaults.CRITIC_PORT)


@dataclass(frozen=True)
class Deadlines:
    """Per-RPC deadlines, seconds. The Brain may be a large VLM; the Critic must keep up with ~20 Hz."""

    plan: float = 30.0
    act: float = 5.0
    evaluate: float = 2.0
    describe: float = 2.0

    def __post_init__(self) -> None:
        for name in ("plan", "act", "evaluate", "describe"):
            if not getattr(self, name) > 0:
                raise ValueError(f"deadline {name} must be > 0 s, got {getattr(self, name)}")


@dataclass(frozen=True)
class Timed(Generic[R]):
    """An RPC's response and its client-side latency in seconds."""

    response: R
    seconds: float


class ModelCallError(Exception):
    """A model-server RPC failed. ``retryable``: the server was unreachable, slow or broken, not the request."""

    def __init__(self, service: str, method: str, code: grpc.StatusCode, detail: str, seconds: float) -> None:
        super().__init__(f"{service}.{method} failed: {code.name}: {detail}")
        self.service = service
        self.method = method
        self.code = code
        self.detail = detail
        self.seconds = seconds

    @property
    def retryable(self) -> bool:
        return self.code not in FATAL_CODES


class ModelClients:
    """One channel per model server, shared by every robot session; TLS when ``tls`` is given."""

    def __init__(self, endpoints: Endpoints | None = None, deadlines: Deadlines | None = None,
                 tls: TLSConfig | None = None) -> None:
        self.endpoints = endpoints or Endpoints()
        self.deadlines = deadlines or Deadlines()
        self._channels = {name: _channel(getattr(self.endpoints, name), tls)
                          for name in ("brain", "cerebellum", "critic")}
        self._brain = brain_pb2_grpc.BrainStub(self._channels["brain"])
        self._cerebellum = cerebellum_pb2_grpc.CerebellumStub(self._channels["cerebellum"])
        self._critic = critic_pb2_grpc.CriticStub(self._channels["critic"])
        self._describe = {"brain": self._brain.Describe, "cerebellum": self._cerebellum.Describe,
                          "critic": self._critic.Describe}
        self._cameras: dict[str, frozenset[str]] = {}  # each server's card's cameras, once asked

    async def _observation(self, service: str, observation: common_pb2.Observation, robot: str
                           ) -> common_pb2.Observation:
        """``observation`` cut to the cameras ``service`` reads (its card asked first if not known yet), its frame
        bytes counted."""
        if service not in self._cameras:
            try:
                card = await self._describe[service](common_pb2.DescribeRequest(), timeout=self.deadlines.describe)
            except grpc.aio.AioRpcError:
                card = None  # the call itself will say what is wrong with the server
            if card is not None:
                self._cameras[service] = frozenset(card.cameras)
        sent = only_cameras(observation, self._cameras.get(service))
        FRAME_BYTES.labels(robot=robot, link=service).inc(frame_bytes(sent))
        return sent

    async def plan(self, observation: common_pb2.Observation, instruction: str, memory: str,
                   *, robot: str) -> Timed[brain_pb2.PlanResponse]:
        """g_t <- Brain(O_t, l, m); ``memory`` "" is None."""
        request = brain_pb2.PlanRequest(observation=await self._observation("brain", observation, robot),
                                        instruction=instruction, memory=memory)
        return await self._call("brain", "Plan", robot, self.deadlines.plan,
                                lambda t: self._brain.Plan(request, timeout=t))

    async def act(self, observation: common_pb2.Observation, subtask: str, epoch: int, *, robot: str,
                  horizon: int = 0, sample_seed: int = 0) -> Timed[common_pb2.ActionChunk]:
        """A <- Cerebellum(O_t, s_t, g_t) for plan ``epoch``; ``horizon`` 0 is the server's default H;
        ``sample_seed`` 0 lets the server seed a sampling policy's noise from the request."""
        request = cerebellum_pb2.ActRequest(observation=await self._observation("cerebellum", observation, robot),
                                            subtask=subtask, epoch=epoch, horizon=horizon, sample_seed=sample_seed)
        return await self._call("cerebellum", "Act", robot, self.deadlines.act,
                                lambda t: self._cerebellum.Act(request, timeout=t))

    async def evaluate(self, observation: common_pb2.Observation, subtask: str,
                       *, robot: str) -> Timed[critic_pb2.EvaluateResponse]:
        """y_t, V_t <- Critic(O_t, g_t)."""
        request = critic_pb2.EvaluateRequest(observation=await self._observation("critic", observation, robot),
                                             subtask=subtask)
        return await self._call("critic", "Evaluate", robot, self.deadlines.evaluate,
                                lambda t: self._critic.Evaluate(request, timeout=t))

    async def _call(self, service: str, method: str, robot: str, deadline: float,
                    invoke: Callable[[float], Awaitable[R]]) -> Timed[R]:
        start = time.perf_counter()  # monotonic
        try:
            response = await invoke(deadline)
        except grpc.aio.AioRpcError as e:
            if e.code() not in FATAL_CODES:  # down or restarted, perhaps with another backend: ask its card again
                self._cameras.pop(service, None)
            raise ModelCallError(service, method, e.code(), e.details() or "", time.perf_counter() - start) from e
        seconds = time.perf_counter() - start
        RPC_SECONDS.labels(robot=robot, service=service, method=method).observe(seconds)
        return Timed(response, seconds)

    async def close(self) -> None:
        """Close the channels."""
        for channel in self._channels.values():
            await channel.close()


def _channel(target: str, tls: TLSConfig | None) -> grpc.aio.Channel:
    if tls is None:
        return grpc.aio.insecure_channel(target, options=CHANNEL_OPTIONS)
    return grpc.aio.secure_channel(target, tls.channel_credentials(), options=CHANNEL_OPTIONS)
