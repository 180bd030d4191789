"""The Brain's plug-in interface and registry."""

from __future__ import annotations

import abc

from services.common.backend import Backend
from trisystem.observation import RobotObservation

# name -> "module:Class"; a backend's module is imported only when chosen.
BACKENDS: dict[str, str] = {
    "oracle": "services.brain.oracle:OracleBrain",
    "florence2": "services.brain.learned.backend:Florence2Brain",
    "hf": "services.brain.hf:HFBrain",
}


class BrainBackend(Backend):
    """g_t ~ pi(. | O_t, l, m): the next subtask from the observation, instruction and memory."""

    @abc.abstractmethod
    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        """The next subtask string (one of the task vocabulary, or its terminal string). ``memory`` "" is None.

        Raise ``ValueError`` for an input this backend cannot serve (the client gets INVALID_ARGUMENT).
        """
