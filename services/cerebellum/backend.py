"""The Cerebellum's plug-in interface and registry."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.common.backend import Backend
from trisystem.observation import RobotObservation

BACKENDS: dict[str, str] = {
    "scripted": "services.cerebellum.scripted:ScriptedCerebellum",
    "flow": "services.cerebellum.flow.backend:FlowCerebellum",
    "openpi": "services.cerebellum.openpi:OpenpiCerebellum",
    "faulty": "services.cerebellum.faulty:FaultyCerebellum",  # a test double that behaves like a broken model
}

DEFAULT_HORIZON = 50
MAX_HORIZON = 1000  # 50 s of actions at 20 Hz; a larger request is malformed


@dataclass(frozen=True)
class ActInput:
    """One request: the observation, the subtask (or the instruction, Single), the chunk length, and the seed of
    a sampling policy's noise (from the robot, the epoch and the observation, so a replay samples the same)."""

    obs: RobotObservation
    subtask: str
    horizon: int
    seed: int = 0


class CerebellumBackend(Backend):
    """A_t ~ pi(. | O_t, g_t, s_t): an (H, action_dim) chunk of joint-position targets."""

    def act_batch(self, items: Sequence[ActInput]) -> list[np.ndarray]:
        """The chunks of several requests that arrived together (the server batches concurrent ``Act`` calls).
        One call per item unless the backend runs them as one batch; raise as ``act`` does for the whole batch."""
        return [self.act(i.obs, i.subtask, i.horizon) for i in items]

    @abc.abstractmethod
    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        """An ``(horizon, action_dim)`` float32 chunk for ``subtask`` from observation ``obs``.

        ``subtask`` is a vocabulary subtask, or the task's instruction in the single-system baseline. Raise
        ``ValueError`` for an input this backend cannot serve (the client gets INVALID_ARGUMENT with the text).
        """
