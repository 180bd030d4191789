"""The two-stage annotation of one recorded episode: kinematic keyframes, then retrieval of each interval's label."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from annotation.keyframes import Candidate, KeyframeConfig, propose_keyframes
from annotation.kinematics import ee_paths, grippers
from annotation.retrieval import RetrievalBackend
from annotation.segments import Segment, merge_labels, to_frames
from trisystem.views import CAMERAS

FramesAt = Callable[[Sequence[int]], list[dict[str, np.ndarray]]]


@dataclass(frozen=True)
class PipelineConfig:
    """Both stages' settings."""

    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    samples_per_interval: int = 3  # frames scored per interval between keyframes, spread evenly inside it
    refine_window: int = 30  # frames either side of a boundary searched by the refinement (0: off)
    refine_stride: int = 3  # frames between the scored frames in that search


@dataclass
class EpisodeAnnotation:
    """What the pipeline found in one episode."""

    n_frames: int
    candidates: list[Candidate]
    starts: list[int]  # interval starts: every keyframe but the last frame
    labels: list[str]  # retrieved label per interval
    segments: list[Segment]

    @property
    def frame_labels(self) -> list[str]:
        return to_frames(self.segments, self.n_frames)

    @property
    def kinematic_segments(self) -> list[Segment]:
        """Kinematics alone: every keyframe starts a segment (labels unknown, so boundaries only)."""
        bounds = self.starts + [self.n_frames]
        return [Segment(a, b, f"#{i}") for i, (a, b) in enumerate(zip(bounds, bounds[1:], strict=False))]


def sample_frames(starts: Sequence[int], n_frames: int, per_interval: int) -> list[list[int]]:
    """Frame indices scored for each interval [starts[i], starts[i+1]), evenly spread inside it."""
    bounds = list(starts) + [n_frames]
    out = []
    for a, b in zip(bounds, bounds[1:], strict=False):
        k = min(per_interval, b - a)
        out.append(sorted({int(a + (b - a) * (j + 0.5) / k) for j in range(k)}))
    return out


def annotate_states(states: np.ndarray, frames_at: FramesAt, backend: RetrievalBackend, texts: Sequence[str],
                    config: PipelineConfig = PipelineConfig()) -> EpisodeAnnotation:
    """Annotate one episode from its (T, 14) joint states; ``frames_at(indices)`` returns the camera views
    ({camera: frame}) of those frame indices."""
    n = len(states)
    candidates = propose_keyframes(ee_paths(states), grippers(states), config.keyframes)
    starts = [c.frame for c in candidates if c.frame < n - 1] or [0]
    picks = sample_frames(starts, n, config.samples_per_interval)
    flat = [i for p in picks for i in p]
    scores = backend.score(frames_at(flat), texts)
    labels, row = [], 0
    for p in picks:
        labels.append(texts[int(scores[row:row + len(p)].mean(axis=0).argmax())])
        row += len(p)
    segments = merge_labels(starts, labels, n)
    if config.refine_window > 0:
        segments = refine_boundaries(segments, frames_at, backend, texts, config.refine_window, config.refine_stride)
    return EpisodeAnnotation(n, candidates, starts, labels, segments)


def refine_boundaries(segments: list[Segment], frames_at: FramesAt, backend: RetrievalBackend,
                      texts: Sequence[str], window: int, stride: int) -> list[Segment]:
    """Move each boundary between labels A and B to the split of its neighbourhood that best separates frames
    retrieved as A (before) from frames retrieved as B (after).

    A keyframe marks where the motion changes, which is often a little before or after where one subtask hands
    over to the next (a release, then a retreat that still belongs to the old subtask); the minimum gap keeps the
    proposal from offering the exact frame. The search stays inside the two segments' interiors.
    """
    windows = {i: list(range(max(segments[i - 1].start + 1, segments[i].start - window),
                             min(segments[i].end - 1, segments[i].start + window) + 1, stride))
               for i in range(1, len(segments))}
    frames = sorted({t for ts in windows.values() for t in ts})
    if not frames:
        return list(segments)
    labels = sorted({s.label for s in segments})
    # every window's frames decoded and scored in one pass: decoding the videos is the expensive part
    scores = dict(zip(frames, backend.score(frames_at(frames), labels), strict=True))
    out = list(segments)
    for i, ts in windows.items():
        a, b = out[i - 1], out[i]
        ts = [t for t in ts if t > a.start]  # the previous boundary may have moved into this window
        if len(ts) < 2:
            continue
        margin = np.array([scores[t][labels.index(a.label)] - scores[t][labels.index(b.label)] for t in ts])
        # gain of splitting before ts[k]: A-evidence before it plus B-evidence from it on (margin > 0: looks like A)
        gain = [margin[:k].sum() - margin[k:].sum() for k in range(len(ts) + 1)]
        k = int(np.argmax(gain))
        split = ts[k] if k < len(ts) else min(ts[-1] + stride, b.end - 1)
        out[i - 1] = Segment(a.start, split, a.label)
        out[i] = Segment(split, b.end, b.label)
    return out


def video_sampler(episode, cameras: Sequence[str] = CAMERAS) -> FramesAt:
    """A ``frames_at`` for a recorded episode: decodes each camera once and keeps only the asked-for frames."""
    def frames_at(indices: Sequence[int]) -> list[dict[str, np.ndarray]]:
        wanted = set(indices)
        picked: dict[str, dict[int, np.ndarray]] = {c: {} for c in cameras}
        for c in cameras:
            for t, frame in enumerate(episode.frames(c)):
                if t in wanted:
                    picked[c][t] = frame
        return [{c: picked[c][i] for c in cameras} for i in indices]
    return frames_at
