"""A checkpoint directory: weights (``model.safetensors``), config, tokenizer and one JSON record of how it was made
(the backend's recipe and label settings). Its weights' SHA-256 is what a model card and the manifest report."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

WEIGHTS_FILE = "model.safetensors"


def save(out: Path, model: PreTrainedModel, tokenizer: PreTrainedTokenizerBase, meta_file: str,
         meta: dict[str, Any]) -> None:
    """Write weights, config, tokenizer and ``meta_file`` (JSON, keys sorted) to ``out``."""
    from transformers.utils import logging as hf_logging

    out.mkdir(parents=True, exist_ok=True)
    hf_logging.disable_progress_bar()  # one save per epoch: no shard-writing bar inside the training bar
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    (out / meta_file).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def read_meta(path: Path | str, meta_file: str, what: str) -> dict[str, Any]:
    """The JSON record of a checkpoint; ``FileNotFoundError`` saying it is not a ``what`` checkpoint."""
    meta_path = Path(path) / meta_file
    if not meta_path.exists():
        raise FileNotFoundError(f"{path} is not a {what} checkpoint (no {meta_file})")
    return json.loads(meta_path.read_text())


def save_weights_as(model: PreTrainedModel, tokenizer: PreTrainedTokenizerBase, dst: Path, dtype: torch.dtype) -> None:
    """Weights in ``dtype`` and the tokenizer, for shipping (no optimizer state, no caches)."""
    dst.mkdir(parents=True, exist_ok=True)
    model.to(dtype).save_pretrained(dst)
    tokenizer.save_pretrained(dst)


def file_sha256(path: Path | str) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_sha256(path: Path | str) -> str:
    """SHA-256 of a checkpoint's weights file, the hash a model card reports."""
    weights = Path(path) / WEIGHTS_FILE
    if not weights.exists():
        raise FileNotFoundError(f"no {WEIGHTS_FILE} in {path}")
    return file_sha256(weights)
