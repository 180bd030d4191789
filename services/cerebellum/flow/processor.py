"""Between the robot's numbers and the policy's: normalization of the state and of the action chunk, and the
subtask texts' embeddings. Both travel with the checkpoint (``processor.json``, ``model.safetensors``).

Actions are predicted relative to the current state for the arm joints (a chunk is where the arms go from here,
which keeps the targets small and the same wherever the arms start) and absolute for the two grippers (open and
closed are places, not motions). Each of the 14 numbers is then scaled by its mean and std over the training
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


def relative_mask(action_dim: int) -> np.ndarray:
    """1 for the joints whose action is taken relative to the state, 0 for the grippers."""
    m = np.ones(action_dim, np.float32)
    m[list(GRIPPERS)] = 0.0
    return m


@dataclass
class Normalizer:
    """Means and stds of the state and of the relative action chunk, per joint."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @staticmethod
    def fit(states: np.ndarray, chunks: np.ndarray) -> Normalizer:
        """From training states (N, S) and their absolute action chunks (N, H, A)."""
        rel = relative(chunks, states)
        return Normalizer(states.mean(0), np.maximum(states.std(0), 1e-3), rel.reshape(-1, rel.shape[-1]).mean(0),
                          np.maximum(rel.reshape(-1, rel.shape[-1]).std(0), 1e-3))

    def state(self, s: np.ndarray) -> np.ndarray:
        return ((s - self.state_mean) / self.state_std).astype(np.float32)

    def target(self, chunks: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Absolute chunks (N, H, A) at states (N, S) -> the policy's normalized targets."""
        return ((relative(chunks, states) - self.action_mean) / self.action_std).astype(np.float32)

    def actions(self, out: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The policy's normalized chunks (N, H, A) at states (N, S) -> absolute joint targets."""
        rel = out * self.action_std + self.action_mean
        return (rel + states[:, None, :] * relative_mask(out.shape[-1])).astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k).astype(float).tolist() for k in ("state_mean", "state_std", "action_mean",
                                                                     "action_std")}

    @staticmethod
    def from_json(raw: dict[str, Any]) -> Normalizer:
        return Normalizer(**{k: np.asarray(v, np.float32) for k, v in raw.items()})


def relative(chunks: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Absolute chunks (N, H, A) -> arm joints relative to the state (N, S), grippers absolute."""
    return chunks - states[:, None, :] * relative_mask(chunks.shape[-1])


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
