"""What a trained Critic checkpoint records beside its weights: the label settings it was trained with
(``critic.json``) and its calibration (``calibration.json``, written by ``calibrate``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from services.common.learned.checkpoint import read_meta
from services.critic.learned.labels import LabelConfig
from services.critic.learned.model import META_FILE

CALIBRATION_FILE = "calibration.json"


def checkpoint_labels(path: Path) -> tuple[LabelConfig, dict[str, float], str]:
    """The label config, L_max^g and label source a checkpoint was trained with."""
    meta = read_meta(path, META_FILE, "Critic")
    if "lmax" not in meta:
        raise ValueError(f"{path}: critic.json has no lmax (not a trained checkpoint)")
    return LabelConfig(**meta["labels"]), dict(meta["lmax"]), meta.get("source", "gt")



def load_calibration(checkpoint: Path | str) -> dict[str, Any]:
    """The calibration written next to a checkpoint, or ``{}`` when it has none."""
    path = Path(checkpoint) / CALIBRATION_FILE
    return json.loads(path.read_text()) if path.exists() else {}
