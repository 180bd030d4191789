"""The oracle Critic: the paper's V_t from the twin's privileged progress (an upper bound, not a model).

V_t = subtask_progress - 1, quantized to the B = 101 bins of ``trisystem.progress``; ``<aci>`` while an object
lies fallen and the subtask being judged is not the recovery subtask. Option: ``task`` (vocabulary name).
"""

from __future__ import annotations

from robot_agent.robot import RobotObservation
from robot_agent.twin.task import fallen_objects, subtask_progress
from services.common.backend import Card
from services.common.options import check_known
from services.common.twin import require_privileged, warmup_observation
from services.critic.backend import CriticBackend, Verdict
from trisystem import vocabulary
from trisystem.progress import ANOMALY_TOKEN, BINS, bin_to_value, value_to_bin


class OracleCritic(CriticBackend):
    """C(O_t, g_t) from privileged truth and the proprio state; reads_privileged is set on its card."""

    name = "oracle"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        check_known(self.options, ("task",), self.name)
        self.vocab = vocabulary.load(self.options.get("task", "arrange_tableware"))
        self._warmup_obs: RobotObservation | None = None

    def load(self) -> None:
        self._warmup_obs = warmup_observation()  # builds the twin scene once: nothing else to load

    def warmup(self) -> None:
        assert self._warmup_obs is not None, "load() first"
        for s in self.vocab.subtasks:
            self.evaluate(self._warmup_obs, s.text)

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), bins=BINS, reads_privileged=True, task=self.vocab.task)

    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        truth = require_privileged(obs, "oracle Critic")
        if fallen_objects(truth) and not self.vocab.base_of(subtask).recovery:
            return Verdict(kind="anomaly", text=ANOMALY_TOKEN)
        progress = subtask_progress(subtask, truth, obs.state, self.vocab)
        b = value_to_bin(progress - 1.0)
        return Verdict(kind="progress", text=str(b), value=bin_to_value(b), bin=b)
