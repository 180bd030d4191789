"""The Cerebellum's plug-in interface and registry."""

from __future__ import annotations

import abc

import numpy as np

from services.common.backend import Backend
from trisystem.observation import RobotObservation

BACKENDS: dict[str, str] = {
    "scripted": "services.cerebellum.scripted:ScriptedCerebellum",
}

DEFAULT_HORIZON = 50
MAX_HORIZON = 1000  # 50 s of actions at 20 Hz; a larger request is malformed


class CerebellumBackend(Backend):
    """A_t ~ pi(. | O_t, g_t, s_t): an (H, action_dim) chunk of joint-position targets."""

    @abc.abstractmethod
    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        """An ``(horizon, action_dim)`` float32 chunk for ``subtask`` from observation ``obs``.

        ``subtask`` is a vocabulary subtask, or the task's instruction in the single-system baseline. Raise
        ``ValueError`` for an input this backend cannot serve (the client gets INVALID_ARGUMENT with the text).
        """
