"""The committed checkpoints and their manifest agree: every weights file under models/ has one entry, and each
entry names a file that exists, with its sha256, how it was made and its figures."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "models" / "MANIFEST.json"
WEIGHTS = ("*.safetensors", "*.pt", "*.bin")
FIELDS = {"file", "sha256", "what", "how_made", "metrics", "goals_met", "used_by_default"}


def entries() -> list[dict]:
    return json.loads(MANIFEST.read_text())["models"]


def test_every_weights_file_has_one_entry() -> None:
    on_disk = sorted(str(p.relative_to(ROOT)) for g in WEIGHTS for p in (ROOT / "models").rglob(g))
    listed = [e["file"] for e in entries()]
    assert sorted(listed) == on_disk
    assert len(set(listed)) == len(listed)


@pytest.mark.parametrize("entry", entries(), ids=lambda e: e["file"])
def test_entry_matches_its_file(entry: dict) -> None:
    missing = FIELDS - set(entry)
    assert not missing, f"{entry['file']}: manifest fields missing: {sorted(missing)}"
    path = ROOT / entry["file"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"], f"{entry['file']}: sha256 differs"
    assert entry["how_made"].strip() and entry["metrics"]
