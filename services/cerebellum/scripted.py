"""The scripted Cerebellum: the twin expert's skills turn a subtask into an H-step chunk of joint targets.

It calls ``robot_agent.twin.expert.ExpertPlanner.plan_chunk`` on the observation's proprio state and privileged
object poses (the planner is stateless, so any chunk boundary, preemption or push is fine). A test double and
upper bound for the learned Cerebellum, never presented as one. Options: ``horizon`` (default H = 50),
``task`` (vocabulary name).
"""

from __future__ import annotations

import numpy as np

from robot_agent.robot import RobotObservation
from robot_agent.twin.expert import ExpertPlanner
from robot_agent.twin.scene import CONTROL_HZ
from robot_agent.twin.task import next_subtask
from services.cerebellum.backend import DEFAULT_HORIZON, MAX_HORIZON, CerebellumBackend
from services.common.backend import Card
from services.common.options import get_int
from services.common.twin import TwinBackend, require_privileged


class ScriptedCerebellum(TwinBackend, CerebellumBackend):
    """A_t from the expert planner on privileged truth; reads_privileged is set on its card."""

    name = "scripted"
    known_options = ("horizon", "task")

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.horizon = get_int(self.options, "horizon", DEFAULT_HORIZON, minimum=1)
        if self.horizon > MAX_HORIZON:
            raise ValueError(f"option horizon={self.horizon}: at most {MAX_HORIZON}")
        self._planner: ExpertPlanner | None = None

    def load(self) -> None:
        self._planner = ExpertPlanner(vocab=self.vocab)  # the arms-only IK model
        super().load()

    def warmup(self) -> None:
        for s in self.vocab.subtasks:
            self.act(self.warmup_obs, s.text, self.horizon)

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), horizon=self.horizon, reads_privileged=True, task=self.vocab.task,
                    control_hz=CONTROL_HZ)

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        truth = require_privileged(obs, "scripted Cerebellum")
        assert self._planner is not None, "load() first"
        if subtask == self.vocab.instruction:
            # The single-system baseline gives only the instruction: the expert picks the subtask from truth
            # (the terminal one once the task is done, for which it returns home).
            subtask = next_subtask(truth, "", self.vocab)
        return self._planner.plan_chunk(obs.state, truth, subtask, horizon)
