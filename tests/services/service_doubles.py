"""Test doubles for the server bootstrap: backends with no twin behind them, and request builders.

Importable as ``service_doubles`` (pytest puts this folder on ``sys.path``; subprocess tests set PYTHONPATH).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import grpc
import numpy as np

from services.brain.backend import BrainBackend
from services.cerebellum.backend import DEFAULT_HORIZON, CerebellumBackend
from services.common.backend import BackendOptions, Card
from services.common.testing import RunningServer
from services.critic.backend import CriticBackend
from trisystem import vocabulary
from trisystem.codec import image_to_proto, observation_to_proto, tensor_to_proto
from trisystem.observation import RobotObservation
from trisystem.progress import BINS, bin_to_value
from trisystem.v1 import common_pb2
from trisystem.verdict import Verdict
from trisystem.views import CAMERAS


@dataclass(frozen=True)
class FirstSubtaskOptions(BackendOptions):
    delay: float = 0.0
    gated: bool = False


class FirstSubtaskBrain(BrainBackend):
    """Always names the vocabulary's first subtask; option ``delay`` (s) makes each plan slow; ``gate`` holds
    warm-up until set."""

    name = "first-subtask"

    Options = FirstSubtaskOptions

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.delay = self.options.delay
        self.gate = threading.Event()
        if not self.options.gated:
            self.gate.set()

    def load(self) -> None:
        self.vocab = vocabulary.load()

    def warmup(self) -> None:
        self.gate.wait()

    def card(self) -> Card:
        return Card(backend=self.name)

    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        time.sleep(self.delay)
        return self.vocab.subtasks[0].text


class BrokenBrain(FirstSubtaskBrain):
    """Fails to load."""

    def load(self) -> None:
        raise OSError("no weights here")


class HoldCerebellum(CerebellumBackend):
    """Holds the current joint positions for H steps."""

    name = "hold"

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def card(self) -> Card:
        return Card(backend=self.name, horizon=DEFAULT_HORIZON)

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        return np.tile(obs.state, (horizon, 1)).astype(np.float32)


class HalfwayCritic(CriticBackend):
    """Always says bin 50."""

    name = "halfway"

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def card(self) -> Card:
        return Card(backend=self.name, bins=BINS)

    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        return Verdict(kind="progress", text="50", value=bin_to_value(50), bin=50)


def observation(size: int = 224, cameras: tuple[str, ...] = CAMERAS, seq: int = 7) -> common_pb2.Observation:
    """A well-formed observation with random frames and a zero state."""
    rng = np.random.default_rng(seq)
    return common_pb2.Observation(
        robot_id="test", seq=seq, capture_time=1.0,
        images=[image_to_proto(c, rng.integers(0, 255, (size, size, 3), dtype=np.uint8)) for c in cameras],
        state=tensor_to_proto(np.zeros(14, np.float32)))


def channel(srv: RunningServer) -> grpc.Channel:
    """A client channel with the same raised message limits as the servers."""
    limit = srv.server.config.max_message_bytes
    return grpc.insecure_channel(srv.address, options=[("grpc.max_send_message_length", limit),
                                                       ("grpc.max_receive_message_length", limit)])


def wire(obs: RobotObservation, seq: int = 1) -> common_pb2.Observation:
    """A twin observation as the agent would send it."""
    return observation_to_proto(obs, robot_id="twin", seq=seq, capture_time=0.0)
