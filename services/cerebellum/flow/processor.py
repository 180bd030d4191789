"""Between the robot's numbers and the policy's: normalization of the state and of the action chunk, and the
subtask texts' embeddings. Both travel with the checkpoint (``processor.json``, ``model.safetensors``).

Actions are predicted relative to the current state for the arm joints (a chunk is where the arms go from here,
which keeps the targets small and the same wherever the arms start), or absolute with ``relative_arms`` off (a
chunk is where the arms go, so an arm that is off its path is sent back to it), and absolute for the two grippers
(open and closed are places, not motions). Each of the 14 numbers is then scaled by its mean and std over the training
chunks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.common.learned.text import sentence_embeddings

GRIPPERS = (6, 13)
STATISTICS = ("state_mean", "state_std", "action_mean", "action_std")  # what a checkpoint's normalizer holds


def relative_mask(action_dim: int, arms: bool = True) -> np.ndarray:
    """1 for the joints whose action is taken relative to the state (the arms', unless ``arms`` is False), 0 for
    the grippers."""
    m = np.full(action_dim, 1.0 if arms else 0.0, np.float32)
    m[list(GRIPPERS)] = 0.0
    return m


@dataclass
class Normalizer:
    """Means and stds of the state and of the action chunk, per joint, and which joints' actions are taken relative
    to the state (``relative``, 1 or 0 per joint)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    relative: np.ndarray

    @staticmethod
    def fit(states: np.ndarray, chunks: np.ndarray, relative: np.ndarray) -> Normalizer:
        """From training states (N, S) and their absolute action chunks (N, H, A)."""
        rel = (chunks - states[:, None, :] * relative).reshape(-1, chunks.shape[-1])
        return Normalizer(states.mean(0), np.maximum(states.std(0), 1e-3), rel.mean(0),
                          np.maximum(rel.std(0), 1e-3), relative.astype(np.float32))

    def state(self, s: np.ndarray) -> np.ndarray:
        return ((s - self.state_mean) / self.state_std).astype(np.float32)

    def target(self, chunks: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Absolute chunks (N, H, A) at states (N, S) -> the policy's normalized targets."""
        return ((chunks - states[:, None, :] * self.relative - self.action_mean) / self.action_std).astype(np.float32)

    def actions(self, out: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The policy's normalized chunks (N, H, A) at states (N, S) -> absolute joint targets."""
        return (out * self.action_std + self.action_mean + states[:, None, :] * self.relative).astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        """The statistics; ``relative`` is not written, the config's ``relative_arms`` says it."""
        return {k: getattr(self, k).astype(float).tolist() for k in STATISTICS}

    @staticmethod
    def from_json(raw: dict[str, Any], relative: np.ndarray) -> Normalizer:
        return Normalizer(**{k: np.asarray(raw[k], np.float32) for k in STATISTICS}, relative=relative)


class TextTable:
    """Sentence embeddings of the prompts a policy was trained with; a new string is embedded on first use."""

    def __init__(self, texts: Sequence[str], vectors: torch.Tensor | None = None) -> None:
        self.texts = list(texts)
        vecs = sentence_embeddings(self.texts) if vectors is None else vectors
        self._table = {t: vecs[i] for i, t in enumerate(self.texts)}

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        new = sorted({t for t in texts if t not in self._table})
        if new:
            self._table.update(zip(new, sentence_embeddings(new), strict=True))
        return torch.stack([self._table[t] for t in texts])

    def tensor(self) -> torch.Tensor:
        """The trained prompts' vectors, in ``texts`` order (stored in the checkpoint)."""
        return torch.stack([self._table[t] for t in self.texts])
