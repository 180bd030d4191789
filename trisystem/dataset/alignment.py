"""The twin's accidents aligned with subtask labels that another source (the annotation pipeline) produced.

The twin flags every frame of an attempt that ended in an accident, at the twin's own attempt boundaries. Automatic
labels rarely switch on the same frame: on the paper set they name the next subtask 3-37 frames after the flagged
attempt ended (the twin's retries last 67 frames or more). Read together as they are, each accident leaves a piece of
a few frames that looks like a clean attempt of the failed subtask ending (a false completion to learn) and, where
the flags start before the labels switch, a flagged piece of the previous subtask just as it was completed (a false
accident). Moving each accident's start and end onto the labels' boundary nearest it, within a tolerance shorter
than any real attempt, removes both.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# How far an accident's edge may move: shorter than any retry the twin recorded on the paper set (67 frames or more).
TOLERANCE = 50


def align_intervals(labels: Sequence[str], intervals: Sequence[tuple[int, int]],
                    tolerance: int) -> list[tuple[int, int]]:
    """Each [start, end) of ``intervals`` (in frame order, not overlapping) with start and end moved onto the nearest
    frame where ``labels`` change (or the episode's start or end) within ``tolerance`` frames; an edge with none so
    near stays where it is. An interval never shrinks to nothing and never reaches back before the previous end."""
    n = len(labels)
    bounds = np.array([0, *(t for t in range(1, n) if labels[t] != labels[t - 1]), n])

    def snap(t: int, after: int) -> int:
        near = bounds[(bounds > after) & (np.abs(bounds - t) <= tolerance)]
        return int(near[np.argmin(np.abs(near - t))]) if len(near) else t

    out = []
    last = 0
    for a, b in intervals:
        start = max(snap(int(a), last - 1), last)
        end = max(snap(int(b), start), start + 1)
        out.append((start, end))
        last = end
    return out


def flag_runs(flags: Sequence[bool] | np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True."""
    edges = np.flatnonzero(np.diff(np.asarray(flags, dtype=np.int8), prepend=0, append=0))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def interval_flags(intervals: Sequence[tuple[int, int]], length: int) -> np.ndarray:
    """Per-frame flags, True inside ``intervals``."""
    out = np.zeros(length, dtype=bool)
    for a, b in intervals:
        out[a:b] = True
    return out
