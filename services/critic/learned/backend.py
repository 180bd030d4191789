"""The ``florence2`` Critic backend: a learned Florence-2 critic loaded from a checkpoint directory.

Options (strings, from the server's config):
- ``checkpoint``: a directory written by ``trisystem critic train`` (default: the committed ``models/critic/tiny``);
- or ``recipe=base`` with ``weights_dir``: real Florence-2-base weights from a local directory (not fine-tuned
  into the verdict format, so expect ``no_verdict`` until trained);
- ``threads`` (default 1), ``constrained`` (default true), ``min_valid_mass`` (default 0.5), ``aci_threshold``
  (default: the checkpoint's calibration, else 0.5), ``task`` (vocabulary),
  ``image_size`` (the camera frames the robot sends, default 224; the model resizes them to its own views).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from robot_agent.robot import RobotObservation
from services.common.backend import Card
from services.critic.backend import CriticBackend, Verdict
from services.critic.learned import model as M
from services.critic.learned.calibrate import load_calibration
from services.critic.learned.decoding import DecodeConfig, predict
from trisystem import vocabulary
from trisystem.progress import BINS

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[3] / "models" / "critic" / "tiny"


def _flag(value: str) -> bool:
    v = value.strip().lower()
    if v not in ("1", "0", "true", "false", "yes", "no"):
        raise ValueError(f"expected a boolean option, got {value!r}")
    return v in ("1", "true", "yes")


class Florence2Critic(CriticBackend):
    """C_phi(O_t, g_t) with a Florence-2 model: tiles the three cameras, answers one verdict per call."""

    name = "florence2"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.critic: M.CriticModel | None = None
        self.sha256 = ""
        self.calibration: dict = {}
        self.decode = DecodeConfig(constrained=_flag(self.options.get("constrained", "true")),
                                   min_valid_mass=float(self.options.get("min_valid_mass", "0.5")),
                                   aci_threshold=float(self.options.get("aci_threshold", "0.5")))
        self.threads = int(self.options.get("threads", "1"))
        self.image_size = int(self.options.get("image_size", "224"))
        self.vocab = vocabulary.load(self.options.get("task", "arrange_tableware"))

    def load(self) -> None:
        torch.set_num_threads(self.threads)
        weights_dir = self.options.get("weights_dir", "")
        if self.options.get("recipe", "") == "base" or (weights_dir and "checkpoint" not in self.options):
            if not weights_dir:
                raise ValueError("recipe=base needs weights_dir (a local Florence-2 directory)")
            self.critic = M.build(M.get_recipe("base", weights_dir=weights_dir))
            self.critic.model.eval()
            weights = next(iter(sorted(Path(weights_dir).glob("*.safetensors"))), None)
            self.sha256 = M.file_sha256(weights) if weights else ""
            return
        path = Path(self.options.get("checkpoint", str(DEFAULT_CHECKPOINT)))
        self.critic = M.load(path)
        self.sha256 = M.checkpoint_sha256(path)
        self.calibration = load_calibration(path)
        if "aci_threshold" in self.calibration and "aci_threshold" not in self.options:
            self.decode = dataclasses.replace(self.decode, aci_threshold=float(self.calibration["aci_threshold"]))

    def _require(self) -> M.CriticModel:
        if self.critic is None:
            raise RuntimeError("Florence2Critic used before load()")
        return self.critic

    def warmup(self) -> None:
        critic = self._require()
        h, w = critic.image_shape
        for _ in range(3):
            predict(critic, np.zeros((1, h, w, 3), np.uint8), [self.vocab.subtasks[0].text], self.decode)

    def card(self) -> Card:
        critic = self._require()
        extra = {"recipe": critic.recipe.name, "view_size": str(critic.recipe.view_size),
                 "layout": "tiled row: " + " | ".join(critic.recipe.cameras),
                 "parameters": str(critic.num_parameters()), "constrained": str(self.decode.constrained).lower(),
                 "aci_threshold": str(self.decode.aci_threshold)}
        if self.calibration:
            extra["tau_succ"] = json.dumps({g: c["tau_succ"] for g, c in self.calibration["subtasks"].items()})
        return Card(backend=self.name, checkpoint_sha256=self.sha256, cameras=critic.recipe.cameras, bins=BINS,
                    image_size=self.image_size, task=self.vocab.task, extra=extra)

    def evaluate(self, obs: RobotObservation, subtask: str) -> Verdict:
        critic = self._require()
        if not subtask:
            raise ValueError("subtask is empty")
        try:
            self.vocab.get(subtask)
        except KeyError as e:
            raise ValueError(str(e.args[0])) from None
        tile = critic.tile(obs.images)
        return predict(critic, tile[None], [subtask], self.decode)[0].verdict
