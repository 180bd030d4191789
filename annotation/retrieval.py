"""Subtask grounding by retrieval (paper §3.5, second stage): score camera frames against the vocabulary.

Backends share one interface: ``score(views, texts)`` gives, for each candidate's camera views, a score per
vocabulary string (higher is better). The best-scoring string is the candidate's label.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from trisystem.views import CAMERAS, tile_views


class RetrievalBackend(abc.ABC):
    """Scores each candidate's camera views against every vocabulary string."""

    @abc.abstractmethod
    def score(self, views: Sequence[dict[str, np.ndarray]], texts: Sequence[str]) -> np.ndarray:
        """A (len(views), len(texts)) array of scores; higher means a better match."""

    def retrieve(self, views: Sequence[dict[str, np.ndarray]], texts: Sequence[str]) -> list[str]:
        """The best-scoring string for each candidate."""
        scores = self.score(views, texts)
        return [texts[int(i)] for i in scores.argmax(axis=1)]


class TransformersRetrieval(RetrievalBackend):
    """Any transformers image-text-to-text model from a local directory (Florence-2, Qwen-VL, LLaVA, ...).

    A string's score is its mean per-token log-likelihood as the answer to ``prompt`` given the tiled views;
    the mean, not the sum, so longer phrasings are not penalised for their length.
    """

    def __init__(self, model_dir: str | Path, prompt: str = "Which subtask is the robot doing?",
                 cameras: Sequence[str] = CAMERAS) -> None:
        from transformers import AutoModelForImageTextToText, AutoProcessor

        path = Path(model_dir)
        if not (path / "config.json").exists():
            raise FileNotFoundError(f"no transformers model in {path} (config.json missing)")
        self.processor = AutoProcessor.from_pretrained(path)
        self.model = AutoModelForImageTextToText.from_pretrained(path).eval()
        self.prompt = prompt
        self.cameras = tuple(cameras)

    @torch.inference_mode()
    def score(self, views: Sequence[dict[str, np.ndarray]], texts: Sequence[str]) -> np.ndarray:
        tokenizer = self.processor.tokenizer
        out = np.zeros((len(views), len(texts)))
        for i, v in enumerate(views):
            image = tile_views(v, self.cameras)
            if self.model.config.is_encoder_decoder:
                out[i] = self._score_seq2seq(image, texts, tokenizer)
            else:
                out[i] = self._score_causal(image, texts)
        return out

    def _score_seq2seq(self, image: np.ndarray, texts: Sequence[str], tokenizer) -> np.ndarray:
        inputs = self.processor(images=[image] * len(texts), text=[self.prompt] * len(texts), return_tensors="pt")
        labels = tokenizer(list(texts), return_tensors="pt", padding=True).input_ids
        labels[labels == tokenizer.pad_token_id] = -100
        logits = self.model(**inputs, labels=labels).logits
        return _mean_logprob(logits, labels)

    def _score_causal(self, image: np.ndarray, texts: Sequence[str]) -> np.ndarray:
        scores = []
        prompt_len = self.processor(images=[image], text=[self.prompt], return_tensors="pt").input_ids.shape[1]
        for t in texts:
            inputs = self.processor(images=[image], text=[f"{self.prompt} {t}"], return_tensors="pt")
            labels = inputs.input_ids.clone()
            labels[:, :prompt_len] = -100
            logits = self.model(**inputs).logits[:, :-1]
            scores.append(_mean_logprob(logits, labels[:, 1:])[0])
        return np.asarray(scores)


def _mean_logprob(logits: torch.Tensor, labels: torch.Tensor) -> np.ndarray:
    """Mean log-probability of the labelled tokens (-100 = ignored) per row."""
    logp = torch.log_softmax(logits.float(), dim=-1)
    mask = labels != -100
    picked = logp.gather(-1, labels.clamp(min=0).unsqueeze(-1)).squeeze(-1)
    return ((picked * mask).sum(-1) / mask.sum(-1).clamp(min=1)).numpy()
