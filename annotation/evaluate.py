"""Measure the annotation pipeline against twin truth: both stages, clean and noisy episodes."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from annotation.metrics import boundaries, boundary_f1, edit_score, frame_accuracy
from annotation.pipeline import EpisodeAnnotation
from annotation.segments import from_frames


@dataclass(frozen=True)
class EpisodeScore:
    episode_index: int
    noisy: bool  # recorded with faults, hesitation or jitter
    kinematic_f1: float
    kinematic_precision: float
    pipeline_f1: float
    pipeline_precision: float
    pipeline_recall: float
    frame_accuracy: float
    edit: float


def score_episode(episode_index: int, annotation: EpisodeAnnotation, truth: list[str], noisy: bool,
                  tolerance: int = 15) -> EpisodeScore:
    """Both stages of one episode against the per-frame true labels."""
    true_segments = from_frames(truth)
    actual = boundaries(true_segments)
    kin = boundary_f1(boundaries(annotation.kinematic_segments), actual, tolerance)
    full = boundary_f1(boundaries(annotation.segments), actual, tolerance)
    return EpisodeScore(episode_index, noisy, kin.f1, kin.precision, full.f1, full.precision, full.recall,
                        frame_accuracy(annotation.frame_labels, truth), edit_score(annotation.segments, true_segments))


def summarize(scores: Iterable[EpisodeScore]) -> dict[str, dict[str, float]]:
    """Mean figures per group (all, clean, noisy) and stage."""
    scores = list(scores)
    groups = {"all": scores, "clean": [s for s in scores if not s.noisy], "noisy": [s for s in scores if s.noisy]}
    out: dict[str, dict[str, float]] = {}
    for name, group in groups.items():
        if not group:
            continue
        out[name] = {
            "episodes": len(group),
            "kinematics_only.boundary_f1": float(np.mean([s.kinematic_f1 for s in group])),
            "kinematics_only.boundary_precision": float(np.mean([s.kinematic_precision for s in group])),
            "full_pipeline.boundary_f1": float(np.mean([s.pipeline_f1 for s in group])),
            "full_pipeline.boundary_precision": float(np.mean([s.pipeline_precision for s in group])),
            "full_pipeline.boundary_recall": float(np.mean([s.pipeline_recall for s in group])),
            "full_pipeline.frame_accuracy": float(np.mean([s.frame_accuracy for s in group])),
            "full_pipeline.edit_score": float(np.mean([s.edit for s in group])),
        }
    return out
