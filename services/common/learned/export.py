"""Shipping a trained checkpoint: weights in a smaller dtype, the tokenizer and config, the checkpoint's JSON
records (no optimizer state, no frame cache), and its entry in ``models/MANIFEST.json`` (file, sha256, what it is,
how it was made, its metrics)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from services.common.learned import checkpoint, florence2

MANIFEST = Path(__file__).resolve().parents[3] / "models" / "MANIFEST.json"


def export(src: Path | str, dst: Path | str, records: Sequence[str], dtype: torch.dtype = torch.float16) -> str:
    """Copy the trained checkpoint ``src`` to ``dst`` with weights in ``dtype`` and the JSON ``records`` that exist
    beside them. Returns the weights' SHA-256."""
    src, dst = Path(src), Path(dst)
    model, tok = florence2.load_trained(src)
    checkpoint.save_weights_as(model, tok, dst, dtype)
    for name in records:
        if (src / name).exists():
            shutil.copyfile(src / name, dst / name)
    return checkpoint.checkpoint_sha256(dst)


def update_manifest(weights: Path, fields: dict[str, Any], manifest: Path = MANIFEST) -> dict[str, Any]:
    """Write the manifest entry of ``weights`` (path relative to the manifest's repository): its sha256 always, and
    ``fields`` (what, how_made, metrics, ...) over what the entry held. Returns the entry."""
    root = manifest.parent.parent
    try:
        name = str(Path(weights).resolve().relative_to(root.resolve()))
    except ValueError:
        raise ValueError(f"{weights} is not inside the repository of {manifest}") from None
    doc = json.loads(manifest.read_text()) if manifest.exists() else {"models": []}
    entry = next((m for m in doc["models"] if m["file"] == name), None)
    if entry is None:
        entry = {"file": name}
        doc["models"].append(entry)
    entry.update(fields)
    entry["sha256"] = checkpoint.file_sha256(weights)
    manifest.write_text(json.dumps(doc, indent=2) + "\n")
    return entry
