"""The ``florence2`` Critic backend: a learned Florence-2 critic loaded from a checkpoint directory.

It loads a checkpoint directory written by ``trisystem critic train`` (default: the committed
``models/critic/tiny``), or real Florence-2-base weights from a local directory (``recipe=base`` with
``weights_dir``; not fine-tuned into the verdict format, so expect ``no_verdict`` until trained). Its options are
``Florence2CriticOptions``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.common.backend import BackendOptions, Card
from services.common.learned.checkpoint import checkpoint_sha256, file_sha256
from services.critic.backend import CriticBackend
from services.critic.learned import model as M
from services.critic.learned.checkpoint import load_calibration
from services.critic.learned.decoding import DecodeConfig, predict
from trisystem import vocabulary
from trisystem.observation import RobotObservation
from trisystem.progress import BINS
from trisystem.verdict import Verdict

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[3] / "models" / "critic" / "tiny"


@dataclass(frozen=True)
class Florence2CriticOptions(BackendOptions):
    checkpoint: str = ""  # a trained checkpoint directory; "" = the committed models/critic/tiny
    recipe: str = ""  # "base" with weights_dir: real Florence-2-base weights, not fine-tuned
    weights_dir: str = ""
    threads: int = 1
    constrained: bool = True
    min_valid_mass: float = 0.5
    aci_threshold: float | None = None  # None: the checkpoint's calibration, else 0.5
    value: str = "expected"  # the bin answered: the most likely, or the nearest to the expectation (decoding.py)
    image_size: int = 224  # the camera frames the robot sends; the model resizes them to its views

    def __post_init__(self) -> None:
        if self.recipe not in ("", "base"):
            raise ValueError(f"option recipe={self.recipe!r}: only 'base' (with weights_dir) is loaded by name")
        if self.recipe == "base" and not self.weights_dir:
            raise ValueError("recipe=base needs weights_dir (a local Florence-2 directory)")
        if self.threads < 1 or self.image_size < 1:
            raise ValueError(f"options threads={self.threads} and image_size={self.image_size} must be >= 1")


class Florence2Critic(CriticBackend):
    """C_phi(O_t, g_t) with a Florence-2 model: tiles the three cameras, answers one verdict per call."""

    name = "florence2"
    Options = Florence2CriticOptions
    options: Florence2CriticOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        o = self.options
        self.critic: M.CriticModel | None = None
        self.sha256 = ""
        self.calibration: dict = {}
        self.decode = DecodeConfig(constrained=o.constrained, min_valid_mass=o.min_valid_mass,
                                   aci_threshold=0.5 if o.aci_threshold is None else o.aci_threshold, value=o.value)
        self.vocab = vocabulary.load(o.task)

    def load(self) -> None:
        o = self.options
        torch.set_num_threads(o.threads)
        if o.recipe == "base" or (o.weights_dir and not o.checkpoint):
            self.critic = M.build(M.get_recipe("base", weights_dir=o.weights_dir))
            self.critic.model.eval()
            weights = next(iter(sorted(Path(o.weights_dir).glob("*.safetensors"))), None)
            self.sha256 = file_sha256(weights) if weights else ""
            return
        path = Path(o.checkpoint or DEFAULT_CHECKPOINT)
        self.critic = M.load(path)
        self.sha256 = checkpoint_sha256(path)
        self.calibration = load_calibration(path)
        if "aci_threshold" in self.calibration and o.aci_threshold is None:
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
                 "aci_threshold": str(self.decode.aci_threshold), "value": self.decode.value}
        if self.calibration:
            extra["tau_succ"] = json.dumps({g: c["tau_succ"] for g, c in self.calibration["subtasks"].items()})
        return Card(backend=self.name, checkpoint_sha256=self.sha256, cameras=critic.recipe.cameras, bins=BINS,
                    image_size=self.options.image_size, task=self.vocab.task, extra=extra)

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
