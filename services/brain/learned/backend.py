"""The ``florence2`` Brain backend: the learned Brain from a checkpoint directory. It reads the cameras only
(never the privileged block), answers with constrained decoding, and refuses with ``no_plan`` (ABORTED, naming
the answer it preferred) rather than guess."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.brain.backend import BrainBackend
from services.brain.learned import model as M
from services.brain.learned.decoding import DecodeConfig, plan
from services.common.backend import BackendOptions, Card, NoAnswer
from services.common.learned.checkpoint import checkpoint_sha256
from trisystem import vocabulary
from trisystem.observation import RobotObservation

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[3] / "models" / "brain" / "tiny"


@dataclass(frozen=True)
class Florence2BrainOptions(BackendOptions):
    checkpoint: str = ""  # a directory written by ``trisystem brain train``; "" = models/brain/tiny
    threads: int = 1
    min_prob: float = 0.5  # share of the allowed answers' probability the plan needs
    image_size: int = 224

    def __post_init__(self) -> None:
        if self.threads < 1 or self.image_size < 1 or not 0.0 <= self.min_prob <= 1.0:
            raise ValueError(f"options threads={self.threads}, image_size={self.image_size} must be >= 1 and "
                             f"min_prob={self.min_prob} in [0, 1]")


class Florence2Brain(BrainBackend):
    """g_t from the learned Brain on the three cameras, the instruction and the memory."""

    name = "florence2"
    Options = Florence2BrainOptions
    options: Florence2BrainOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self.brain: M.BrainModel | None = None
        self.sha256 = ""
        self.path = Path(self.options.checkpoint or DEFAULT_CHECKPOINT)
        self.decode = DecodeConfig(min_prob=self.options.min_prob)

    def load(self) -> None:
        torch.set_num_threads(self.options.threads)
        self.brain = M.load(self.path)
        self.sha256 = checkpoint_sha256(self.path)

    def _require(self) -> M.BrainModel:
        if self.brain is None:
            raise RuntimeError("Florence2Brain used before load()")
        return self.brain

    def warmup(self) -> None:
        size = self.options.image_size
        obs = RobotObservation(images={c: np.zeros((size, size, 3), np.uint8) for c in self._require().recipe.cameras},
                               state=np.zeros(14, np.float32))
        for _ in range(3):
            with contextlib.suppress(NoAnswer):  # a blank scene may well have no plan; warm-up only runs the model
                self.plan(obs, self.vocab.instruction, "")

    def card(self) -> Card:
        b = self._require()
        return Card(backend=self.name, checkpoint_sha256=self.sha256, cameras=b.recipe.cameras,
                    image_size=self.options.image_size, task=self.vocab.task,
                    extra={"recipe": b.recipe.name, "view_size": str(b.recipe.view_size),
                           "arm_explicit": str(b.recipe.train.arm_explicit).lower(),
                           "min_prob": str(self.options.min_prob), "parameters": str(b.num_parameters())})

    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        b = self._require()
        if instruction != self.vocab.instruction:
            raise ValueError(f"this Brain was trained on {self.vocab.task} only: instruction {instruction!r} is not "
                             f"{self.vocab.instruction!r}")
        answer = plan(b, b.recipe.tile(obs.images)[None], [instruction], [memory], self.decode)[0]
        if answer.subtask is None:
            raise NoAnswer(f"no_plan: the Brain preferred {answer.preferred!r} with p={answer.prob:.2f} "
                           f"(needs {self.decode.min_prob}) and put {answer.mass:.2g} on the allowed answers")
        return answer.subtask
