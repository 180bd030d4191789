"""The Critic's plug-in interface, verdict type and registry."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Literal

from robot_agent.robot import RobotObservation
from services.common.backend import Backend

BACKENDS: dict[str, str] = {
    "oracle": "services.critic.oracle:OracleCritic",
    "florence2": "services.critic.learned.backend:Florence2Critic",
}

PROMPT = "Evaluate the progress for task: {subtask}"  # paper §3.3


@dataclass(frozen=True)
class Verdict:
    """One Critic answer. ``progress``: value in [-1, 0] and its bin; ``anomaly``: the model said <aci>;
    ``no_verdict``: the text was neither (reported, never guessed)."""

    kind: Literal["progress", "anomaly", "no_verdict"]
    text: str
    value: float | None = None
    bin: int | None = None


class CriticBackend(Backend):
    """C_phi(O_t, g_t)."""

    @abc.abstractmethod
    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        """The verdict for ``subtask`` on observation ``obs``.

        Raise ``ValueError`` for an input this backend cannot serve (the client gets INVALID_ARGUMENT).
        """
