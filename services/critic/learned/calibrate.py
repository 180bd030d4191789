"""Calibration of the preemption thresholds per subtask from validation episodes (written next to the checkpoint).

tau_succ(g): the Critic's completion trigger is V_pred > tau_succ. Candidates sit halfway between bins (so the
trigger is "predicted bin >= b") for b in ``min_bin``..100; each is scored over the completed validation segments of
g by the trigger timing error (first frame with V_pred > tau, minus the segment's last frame): early triggers count
``early_weight`` times (a premature preemption abandons an unfinished subtask), a segment that never triggers
counts L_max^g frames. The lowest score wins; ties go to the higher tau. A subtask without validation segments, or
on which no candidate ever fires, keeps the paper's default.

aci_threshold (one for all subtasks): the share of ``<aci>`` among the verdict tokens from which the Critic answers
``<aci>``. Candidates ``ACI_THRESHOLDS`` are scored on the validation episodes by ``<aci>`` recall minus false alarms
per episode, both counted through the runtime's ``<aci>`` gate (``metrics``; one missed accident weighs as much as
one false preemption per episode); ties go to the higher recall
(a missed accident is the costlier error), then to the higher threshold. Without accidents in the validation
episodes the default 0.5 stays.

N_stag(g) (proposed, not imposed): Algorithm 1 counts critic ticks since V last set a new maximum. Over the completed
validation segments, the longest such stall before completion is measured; the proposal is ``margin`` times that
(never below ``min_n_stag``). The orchestrator keeps the paper's N_stag = 180 unless configured to use it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.checkpoint import CALIBRATION_FILE, checkpoint_labels
from services.critic.learned.metrics import compute
from services.critic.learned.model import META_FILE
from services.critic.learned.predictions import run_predictions
from trisystem.dataset.reader import open_dataset
from trisystem.jsonable import json_safe
from trisystem.progress import N_STAG, TAU_SUCC

ACI_THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98)


@dataclass(frozen=True)
class CalibrationConfig:
    min_bin: int = 70
    early_weight: float = 2.0
    margin: float = 1.5
    min_n_stag: int = 20


def longest_stall(values: np.ndarray) -> int:
    """The longest run of ticks without a new maximum of V (NaN ticks count as no improvement)."""
    vmax = -math.inf
    run = best = 0
    for v in values:
        if not np.isnan(v) and v > vmax:
            vmax = float(v)
            run = 0
        else:
            run += 1
            best = max(best, run)
    return best


def trigger_error(values: np.ndarray, tau: float) -> int | None:
    """Frames from the segment's last frame to the first V > tau (negative = early); None if it never fires."""
    hits = np.flatnonzero(np.nan_to_num(values, nan=-math.inf) > tau)
    return int(hits[0]) - (len(values) - 1) if len(hits) else None


def calibrate_subtask(segments: list[np.ndarray], lmax: float, config: CalibrationConfig = CalibrationConfig()
                      ) -> dict[str, Any]:
    """tau_succ and the proposed N_stag from the predicted values of one subtask's completed segments."""
    best: tuple[float, float] | None = None
    for b in range(100, config.min_bin - 1, -1):
        tau = (b - 0.5) / 100 - 1.0
        score = 0.0
        for vals in segments:
            err = trigger_error(vals, tau)
            score += lmax if err is None else (config.early_weight * -err if err < 0 else err)
        score /= len(segments)
        if best is None or score < best[1] - 1e-9:
            best = (tau, score)
    fires = best is not None and any(trigger_error(v, best[0]) is not None for v in segments)
    tau = best[0] if best is not None and fires else TAU_SUCC  # never fires: nothing to calibrate on
    errors = [trigger_error(v, tau) for v in segments]
    fired = [e for e in errors if e is not None]
    stalls = [longest_stall(v[: (len(v) + e) if e is not None and e < 0 else len(v)]) for v, e in
              zip(segments, errors, strict=True)]
    return {
        "tau_succ": round(tau, 4),
        "segments": len(segments),
        "missed": len(errors) - len(fired),
        "early": sum(1 for e in fired if e < 0),
        "mean_abs_error_frames": float(np.mean(np.abs(fired))) if fired else None,
        "longest_stall_frames": int(max(stalls)),
        "n_stag_proposed": int(max(config.min_n_stag, math.ceil(config.margin * max(stalls)))),
    }


def calibrate_aci_threshold(preds: list, default: float = 0.5) -> dict[str, Any]:
    """The ``<aci>`` threshold with the best recall minus false alarms per episode on ``preds``
    (``metrics.EpisodePredictions`` with diagnostics), and the figures of every candidate."""
    table = []
    for t in ACI_THRESHOLDS:
        fig = compute([p.rethreshold(t) for p in preds])
        table.append({"threshold": t, "aci_recall": fig["aci_recall"],
                      "false_alarms_per_episode": fig["false_alarms_per_episode"]})
    scored = [(r["aci_recall"] - r["false_alarms_per_episode"], r["aci_recall"], r["threshold"]) for r in table
              if r["aci_recall"] == r["aci_recall"]]  # NaN recall: no accident to score on
    best = max(scored)[2] if scored else default
    return {"aci_threshold": best, "candidates": table}


def calibrate(checkpoint: Path, data: list[Path], episodes: list[int] | None = None,
              config: CalibrationConfig = CalibrationConfig(), progress: bool = True) -> dict[str, Any]:
    """Run the Critic on validation episodes of ``data`` and write ``calibration.json`` next to ``checkpoint``.

    Without ``episodes``: the checkpoint's validation split when ``data`` are its training datasets, else every
    episode of ``data``."""
    meta = json.loads((Path(checkpoint) / META_FILE).read_text())
    trained_on = [Path(d).resolve() for d in meta.get("data", [])]
    if episodes is None and trained_on == [Path(d).resolve() for d in data]:
        episodes = list(meta.get("val_episodes", [])) or None
    critic = M.load(checkpoint)
    label_cfg, lmax, source = checkpoint_labels(checkpoint)
    ds = open_dataset(data)
    labels = D.label_episodes(ds, D.episode_segments(ds, source, label_cfg, episodes), lmax, label_cfg)
    preds = run_predictions(critic, ds, labels, progress, other_stride=0)  # only the running subtask's
    per: dict[str, list[np.ndarray]] = {}
    for p in preds:
        for seg in D.completed_segments(p.labels):
            per.setdefault(seg.subtask, []).append(p.value[seg.start:seg.end])
    subtasks = {g: calibrate_subtask(v, lmax.get(g, float(N_STAG)), config) for g, v in sorted(per.items())}
    aci = calibrate_aci_threshold(preds)
    doc = {
        "aci_threshold": aci["aci_threshold"],
        "aci_candidates": aci["candidates"],
        "data": [str(d) for d in data],
        "episodes": [el.index for el in labels],
        "default": {"tau_succ": TAU_SUCC, "n_stag": N_STAG},
        "config": config.__dict__,
        "subtasks": subtasks,
    }
    (Path(checkpoint) / CALIBRATION_FILE).write_text(json.dumps(json_safe(doc), indent=2) + "\n")
    return doc
