"""The Critic's plug-in interface and registry; the verdict type is ``trisystem.verdict``."""

from __future__ import annotations

import abc

from services.common.backend import Backend
from trisystem.observation import RobotObservation
from trisystem.verdict import Verdict

BACKENDS: dict[str, str] = {
    "oracle": "services.critic.oracle:OracleCritic",
    "florence2": "services.critic.learned.backend:Florence2Critic",
}

PROMPT = "Evaluate the progress for task: {subtask}"  # paper §3.3



class CriticBackend(Backend):
    """C_phi(O_t, g_t)."""

    @abc.abstractmethod
    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        """The verdict for ``subtask`` on observation ``obs``.

        Raise ``ValueError`` for an input this backend cannot serve (the client gets INVALID_ARGUMENT).
        """
