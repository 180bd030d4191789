"""Segments: ordered (start, end, label) spans of an episode, and conversions to per-frame labels."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    """Frames ``start`` .. ``end - 1`` carry ``label``."""

    start: int
    end: int
    label: str


def merge_labels(keyframes: list[int], labels: list[str], n_frames: int) -> list[Segment]:
    """Intervals [k_i, k_{i+1}) labelled ``labels[i]`` (the last runs to ``n_frames``), with consecutive
    intervals of the same label merged into one segment (paper §3.5)."""
    if len(keyframes) != len(labels):
        raise ValueError(f"{len(keyframes)} keyframes but {len(labels)} labels")
    if not keyframes or keyframes[0] != 0:
        raise ValueError("the first keyframe must be frame 0")
    if any(b <= a for a, b in zip(keyframes, keyframes[1:], strict=False)) or keyframes[-1] >= n_frames:
        raise ValueError(f"keyframes must increase strictly and stay below {n_frames}: {keyframes}")
    segments: list[Segment] = []
    bounds = list(keyframes) + [n_frames]
    for start, end, label in zip(bounds, bounds[1:], labels, strict=False):
        if segments and segments[-1].label == label:
            segments[-1] = Segment(segments[-1].start, end, label)
        else:
            segments.append(Segment(start, end, label))
    return segments


def to_frames(segments: list[Segment], n_frames: int, fill: str = "") -> list[str]:
    """Per-frame labels from segments; frames no segment covers get ``fill``."""
    out = [fill] * n_frames
    for s in segments:
        out[s.start:s.end] = [s.label] * (s.end - s.start)
    return out


def from_frames(labels: list[str]) -> list[Segment]:
    """Segments of maximal runs of equal per-frame labels."""
    segments: list[Segment] = []
    for t, label in enumerate(labels):
        if segments and segments[-1].label == label:
            segments[-1] = Segment(segments[-1].start, t + 1, label)
        else:
            segments.append(Segment(t, t + 1, label))
    return segments
