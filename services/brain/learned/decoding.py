"""The Brain's answer, constrained to its vocabulary: every allowed answer is scored by its log-likelihood under
the model (teacher forcing, one encoder pass), the scores are normalized over the allowed answers, and the best
one is the plan only if it holds at least ``min_prob`` of that mass and the model itself means an answer
(``min_mass`` of its free-running probability on the allowed ones). Otherwise the answer is ``no_plan``, carrying
the text the model preferred: reported, never guessed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.brain.learned.model import BrainModel
from services.common.learned.florence2 import answer_log_likelihoods


@dataclass(frozen=True)
class DecodeConfig:
    min_prob: float = 0.5  # share of the allowed answers' probability the best one needs
    min_mass: float = 1e-4  # total probability the model puts on the allowed answers (else it means none)

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_prob <= 1.0 or not 0.0 <= self.min_mass <= 1.0:
            raise ValueError(f"min_prob and min_mass must be in [0, 1], got {self.min_prob}, {self.min_mass}")


@dataclass(frozen=True)
class Plan:
    """The decoded answer: the subtask (``None`` for no plan), the text preferred, its share and the mass."""

    subtask: str | None
    preferred: str
    prob: float
    mass: float


@torch.inference_mode()
def plan(brain: BrainModel, tiles: np.ndarray, instructions: list[str], memories: list[str],
         config: DecodeConfig = DecodeConfig()) -> list[Plan]:
    """The constrained answers for a batch of tiled views and their prompts."""
    inputs = brain.batch_inputs(tiles, instructions, memories)
    ll = answer_log_likelihoods(brain.model, inputs, brain.answer_ids, brain.decoder_start_id)
    out = []
    for row in ll:
        if not torch.isfinite(row).all():
            out.append(Plan(None, "<non-finite scores>", 0.0, 0.0))
            continue
        mass = float(torch.exp(row).sum())
        probs = torch.softmax(row, dim=0)
        k = int(probs.argmax())
        ok = float(probs[k]) >= config.min_prob and mass >= config.min_mass
        out.append(Plan(brain.answers[k] if ok else None, brain.answers[k], float(probs[k]), mass))
    return out
