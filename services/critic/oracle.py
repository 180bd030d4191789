"""The oracle Critic: the paper's V_t from the twin's privileged progress (an upper bound, not a model).

V_t = subtask_progress - 1, quantized to the B = 101 bins of ``trisystem.progress``; ``<aci>`` while an object
lies fallen and the subtask being judged is not the recovery subtask. Option: ``task`` (vocabulary name).
"""

from __future__ import annotations

from robot_agent.twin.task import fallen_objects, subtask_progress
from services.common.backend import Card
from services.common.twin import TwinBackend, require_privileged
from services.critic.backend import CriticBackend
from trisystem.observation import RobotObservation
from trisystem.progress import ANOMALY_TOKEN, BINS, bin_to_value, value_to_bin
from trisystem.verdict import Verdict


class OracleCritic(TwinBackend, CriticBackend):
    """C(O_t, g_t) from privileged truth and the proprio state; reads_privileged is set on its card."""

    name = "oracle"

    def warmup(self) -> None:
        for s in self.vocab.subtasks:
            self.evaluate(self.warmup_obs, s.text)

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), bins=BINS, reads_privileged=True, task=self.vocab.task)

    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        truth = require_privileged(obs, "oracle Critic")
        if fallen_objects(truth) and not self.vocab.base_of(subtask).recovery:
            return Verdict(kind="anomaly", text=ANOMALY_TOKEN)
        progress = subtask_progress(subtask, truth, obs.state, self.vocab)
        b = value_to_bin(progress - 1.0)
        return Verdict(kind="progress", text=str(b), value=bin_to_value(b), bin=b)
