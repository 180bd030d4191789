"""Shipping a trained checkpoint: weights in a smaller dtype, the tokenizer and config, the checkpoint's JSON
records (no optimizer state, no frame cache), and its entry in ``models/MANIFEST.json`` (file, sha256, what it is,
how it was made, its metrics)."""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from services.common.learned import checkpoint, florence2

WeightsWriter = Callable[[Path, Path], None]  # (trained checkpoint, shipped one): writes the weights it ships

MANIFEST = Path(__file__).resolve().parents[3] / "models" / "MANIFEST.json"


def florence2_weights(dtype: torch.dtype = torch.float16) -> WeightsWriter:
    """A Florence-2 checkpoint's weights in ``dtype``, with its tokenizer and config."""

    def write(src: Path, dst: Path) -> None:
        model, tok = florence2.load_trained(src)
        checkpoint.save_weights_as(model, tok, dst, dtype)

    return write


def export(src: Path | str, dst: Path | str, records: Sequence[str], write_weights: WeightsWriter) -> str:
    """Copy the trained checkpoint ``src`` to ``dst``: the weights as ``write_weights`` writes them and the JSON
    ``records`` that exist beside them. Returns the weights' SHA-256."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    write_weights(src, dst)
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a ``... export`` command."""
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default="float16")
    p.add_argument("--manifest", default="", help="write the checkpoint's entry (sha256, and the fields below) into "
                   "this manifest, e.g. models/MANIFEST.json")
    p.add_argument("--what", default="", help="manifest: what the model is")
    p.add_argument("--how-made", default="", help="manifest: the commands that made it")
    p.add_argument("--metrics", default="", help="manifest: a JSON file of its figures (lists left out)")


def command(args: argparse.Namespace, records: Sequence[str], writer: Callable[[torch.dtype], WeightsWriter]) -> int:
    """Run a ``... export`` command: export, print the sha256, write the manifest entry if asked."""
    sha = export(Path(args.checkpoint), Path(args.out), records, writer(getattr(torch, args.dtype)))
    print(json.dumps({"out": args.out, "sha256": sha}))
    if args.manifest:
        fields: dict[str, Any] = {k: v for k, v in (("what", args.what), ("how_made", args.how_made)) if v}
        if args.metrics:  # the figures, not the per-episode lists behind them
            doc = json.loads(Path(args.metrics).read_text())
            fields["metrics"] = {"source": args.metrics, **{k: v for k, v in doc.items() if not isinstance(v, list)}}
        entry = update_manifest(Path(args.out) / checkpoint.WEIGHTS_FILE, fields, Path(args.manifest))
        print(f"manifest {args.manifest}: entry {entry['file']} written")
    return 0
