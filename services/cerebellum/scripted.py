"""The scripted Cerebellum: the twin expert's skills turn a subtask into an H-step chunk of joint targets.

It calls ``robot_agent.twin.expert.ExpertPlanner.plan_chunk`` on the observation's proprio state and privileged
object poses (the planner is stateless, so any chunk boundary, preemption or push is fine). A test double and
upper bound for the learned Cerebellum, never presented as one. Options: ``horizon`` (default H = 50),
``task`` (vocabulary name).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from robot_agent.twin.expert import ExpertPlanner
from robot_agent.twin.scene import CONTROL_HZ
from robot_agent.twin.task import next_subtask
from services.cerebellum.backend import DEFAULT_HORIZON, MAX_HORIZON, CerebellumBackend
from services.common.backend import BackendOptions, Card
from services.common.twin import TwinBackend, require_privileged
from trisystem.observation import RobotObservation


@dataclass(frozen=True)
class ScriptedOptions(BackendOptions):
    horizon: int = DEFAULT_HORIZON  # H, the chunk length when a request asks for none

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise ValueError(f"option horizon={self.horizon}: must be in 1..{MAX_HORIZON}")


class ScriptedCerebellum(TwinBackend, CerebellumBackend):
    """A_t from the expert planner on privileged truth; reads_privileged is set on its card."""

    name = "scripted"
    Options = ScriptedOptions
    options: ScriptedOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.horizon = self.options.horizon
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
