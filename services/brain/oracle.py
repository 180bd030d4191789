"""The oracle Brain: names the next subtask from the twin's privileged truth (an upper bound, not a model).

It applies ``robot_agent.twin.task.next_subtask`` to the object poses, with the short-term memory m passed along.
Options: ``arm_explicit`` (true: the Table-2 phrasing "... with the left arm"), ``task`` (vocabulary name).
"""

from __future__ import annotations

from dataclasses import dataclass

from robot_agent.twin.task import next_subtask
from services.brain.backend import BrainBackend
from services.common.backend import BackendOptions, Card
from services.common.twin import TwinBackend, require_privileged
from trisystem.observation import RobotObservation


@dataclass(frozen=True)
class OracleBrainOptions(BackendOptions):
    arm_explicit: bool = False  # the Table-2 phrasing: "... with the left arm"


class OracleBrain(TwinBackend, BrainBackend):
    """g_t from privileged truth; reads_privileged is set on its card."""

    name = "oracle"
    Options = OracleBrainOptions
    options: OracleBrainOptions

    def warmup(self) -> None:
        self.plan(self.warmup_obs, self.vocab.instruction, "")

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), reads_privileged=True, task=self.vocab.task,
                    extra={"arm_explicit": str(self.options.arm_explicit).lower()})

    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        truth = require_privileged(obs, "oracle Brain")
        if instruction != self.vocab.instruction:
            raise ValueError(f"the oracle Brain serves {self.vocab.task} only: instruction {instruction!r} is not "
                             f"{self.vocab.instruction!r}")
        return next_subtask(truth, memory, self.vocab, arm_explicit=self.options.arm_explicit)
