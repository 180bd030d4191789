"""Segmentation metrics against twin truth: boundary F1 at a tolerance, frame accuracy, segmental edit score."""

from __future__ import annotations

from dataclasses import dataclass

from annotation.segments import Segment


@dataclass(frozen=True)
class BoundaryScore:
    precision: float
    recall: float
    f1: float
    true_positives: int
    predicted: int
    actual: int


def boundaries(segments: list[Segment]) -> list[int]:
    """The frames where a new segment starts, excluding frame 0."""
    return [s.start for s in segments if s.start > 0]


def boundary_f1(predicted: list[int], actual: list[int], tolerance: int = 15) -> BoundaryScore:
    """One-to-one matching of predicted to true boundaries within ``tolerance`` frames, closest pairs first."""
    pairs = sorted((abs(p - a), i, j) for i, p in enumerate(predicted) for j, a in enumerate(actual)
                   if abs(p - a) <= tolerance)
    used_p: set[int] = set()
    used_a: set[int] = set()
    for _, i, j in pairs:
        if i not in used_p and j not in used_a:
            used_p.add(i)
            used_a.add(j)
    tp = len(used_p)
    precision = tp / len(predicted) if predicted else float(not actual)
    recall = tp / len(actual) if actual else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return BoundaryScore(precision, recall, f1, tp, len(predicted), len(actual))


def frame_accuracy(predicted: list[str], actual: list[str]) -> float:
    """Share of frames whose label matches."""
    if len(predicted) != len(actual):
        raise ValueError(f"{len(predicted)} predicted frames vs {len(actual)} true frames")
    if not actual:
        return 1.0
    return sum(p == a for p, a in zip(predicted, actual, strict=True)) / len(actual)


def edit_score(predicted: list[Segment], actual: list[Segment]) -> float:
    """Segmental edit score in [0, 1]: 1 - Levenshtein(label sequences) / max(lengths) (Lea et al. 2016)."""
    a = [s.label for s in predicted]
    b = [s.label for s in actual]
    if not a and not b:
        return 1.0
    row = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, y in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (x != y))
    return 1.0 - row[-1] / max(len(a), len(b))
