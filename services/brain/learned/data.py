"""The Brain's samples: the moments the runtime asks it, read off annotated episodes (``subtask_auto`` by default).

The labels' runs are the subtask segments, split where an attempt the twin flagged as an accident ends and the same
subtask is tried again (``attempts``: the retry has the accident's label, so the run alone hides the accident; most
accidents of the paper set are retries: a missed grasp, a drop). At each moment the sample is the frame, the memory
m the runtime would send and the subtask that follows:

- ``start``: the first frames, m = None, the first segment's subtask;
- ``completed``: around each segment's end, m = "g completed", the next segment's subtask (the terminal string
  after the last one);
- ``accident``: around the end of a segment that the twin recorded ending in an accident (``Episode.accidents``:
  aligned with automatic labels by ``trisystem.dataset.alignment``), m = "accident happened", the next segment's
  subtask: a retry, or righting the cup when the accident knocked it over. Where the labels switch later than the
  twin's attempt ended (on the paper set, 96 of 303 accidents, by up to 37 frames), every ``lead_stride``-th
  frame from the twin's end on is a sample too: the Critic's ``<aci>`` comes at the accident, not at the labels'
  switch;
- ``stagnation``: frames of a segment up to its last ``window``, m = "stagnation timeout", the segment's own
  subtask (after the reset the work is still to do, whatever is already done);
- ``alarm``: frames inside a segment without an accident, m = "accident happened", the segment's own subtask: a
  false ``<aci>`` from the Critic, where the scene shows what is left to do;
- a cup knocked over beside a subtask that went on to its completion (``twin collect --late-right``) makes no
  moment of its own: the completion is answered by righting it, as the labels say, and no ``stagnation`` or
  ``alarm`` sample is drawn while it lies;
- parked arms (frames the twin recorded as ``park``: ``twin collect --park`` after a completion, ``--stall``
  partway through an attempt that resumes after it): every ``park_stride``-th one is a ``stagnation`` sample
  answered by the subtask the labels name right after the park: after a stagnation reset the runtime shows the
  arms at home with some goals done, and perhaps the running one half done.

``window`` frames on each side of a boundary are samples too: the runtime's frame is never exactly the boundary
frame. With ``arm_explicit`` the subtasks (answers and memories) are each attempt's recorded arm-explicit phrasing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.brain.learned.model import BrainTrainConfig
from services.common.learned.tiles import ViewSpec, cached_tiles
from trisystem import vocabulary
from trisystem.dataset.columns import KNOCK_FAULTS, PARK_FAULT
from trisystem.dataset.reader import DatasetUnion, Episode

KINDS = ("start", "completed", "accident", "stagnation", "alarm")


@dataclass(frozen=True)
class Moment:
    episode: int
    frame: int
    kind: str
    memory: str
    target: str
    offset: int | None = None  # frames from the boundary asked about: the segment's end, or the episode's start


def runs(labels: Sequence[str], terminal: str) -> list[tuple[int, int, str]]:
    """(start, end, label) of each run of one label (empty and terminal frames split runs and are left out)."""
    out: list[tuple[int, int, str]] = []
    start = 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            if labels[start] and labels[start] != terminal:
                out.append((start, t, str(labels[start])))
            start = t
    return out


def attempts(labels: Sequence[str], accident_ends: Sequence[int], terminal: str,
             window: int) -> list[tuple[int, int, str, bool]]:
    """(start, end, label, ended in an accident) of each attempt: the label's runs, each split at an accident's end
    (``accident_ends``: the first frame after each attempt that ended in one, aligned with ``labels``) more than
    ``window`` frames inside it. An attempt ended in an accident when one ended within ``window`` frames of its end."""
    ends = np.asarray(accident_ends, dtype=np.int64)
    out = []
    for s, e, g in runs(labels, terminal):
        cuts = [int(t) for t in ends if s + window < t < e - window]
        for a, b in zip([s, *cuts], [*cuts, e], strict=True):
            out.append((a, b, g, bool((np.abs(ends - b) <= window).any())))
    return out


def _explicit(ep: Episode, start: int, end: int, base: str) -> str | None:
    """The arm-explicit phrasing the twin recorded for the attempt in the middle of [start, end)."""
    v = vocabulary.load()
    mid = (start + end) // 2
    for s, e, x in zip(ep.meta.get("segments/start") or [], ep.meta.get("segments/end") or [],
                       ep.meta.get("segments/subtask_explicit") or [], strict=False):
        if s <= mid < e and x and v.base_of(x).text == v.base_of(base).text:
            return str(x)
    return None


def _lead_frames(s: int, e: int, twin_end: int, window: int, stride: int) -> range:
    """Frames of an accident attempt [s, e) between the twin's own end of it and the aligned moment's window."""
    return range(max(s, twin_end - window), max(s, e - window), stride)


def _parked(ep: Episode, labels: Sequence[str], stride: int, terminal: str) -> list[tuple[int, str]]:
    """(frame, the subtask labelled right after the park) for every ``stride``-th frame of each park run (none
    where the recording has no twin faults, as a real robot's)."""
    if stride <= 0 or "fault_gt" not in ep.columns:
        return []
    parks = [(a, b) for a, b, kind in runs([str(f) for f in ep.fault], terminal="") if kind == PARK_FAULT]
    after = [labels[b] if b < len(labels) else "" for _, b in parks]
    return [(f, g) for (a, b), g in zip(parks, after, strict=True) if g and g != terminal
            for f in range(a, b, stride)]


def episode_moments(ep: Episode, index: int, config: BrainTrainConfig, rng: np.random.Generator) -> list[Moment]:
    """Every sample of one episode, ``index`` in the dataset (union) it was read from: ``ep.index`` counts within
    its own part, so it would name another episode's frames."""
    v = vocabulary.load()
    n, w = ep.length, config.window
    labels = [str(x) for x in ep.subtask(config.source)]
    aligned = [b for _, b in ep.accidents(config.source)]
    # align_intervals keeps each accident, in order: the twin's own end of the i-th aligned one
    twin_end = dict(zip(aligned, (b for _, b in ep.accidents()), strict=True))
    segs = attempts(labels, aligned, v.terminal, w)
    knocked = np.isin(ep.fault, KNOCK_FAULTS) if "fault_gt" in ep.columns else np.zeros(n, dtype=bool)
    if config.arm_explicit:
        named = [(s, e, _explicit(ep, s, e, g), a) for s, e, g, a in segs]
        segs = [(s, e, g, a) for s, e, g, a in named if g is not None]
    if not segs:
        return []
    out = [Moment(index, f, "start", "", segs[0][2], f) for f in range(0, min(n, w + 1))]
    for k, (s, e, g, accident) in enumerate(segs):
        nxt = segs[k + 1][2] if k + 1 < len(segs) else v.terminal
        kind, memory = ("accident", v.memory_accident) if accident else ("completed", v.completed(g))
        out += [Moment(index, f, kind, memory, nxt, f - e) for f in range(max(s, e - w), min(n, e + w + 1))]
        if accident:
            ends = [b for b in aligned if abs(b - e) <= w]
            if ends and config.lead_stride > 0:
                lead = _lead_frames(s, e, twin_end[ends[0]], w, config.lead_stride)
                out += [Moment(index, f, kind, memory, nxt, f - e) for f in lead]
            continue
        # stagnation from the segment's first frame (the previous goal just done), alarms clear of its boundary;
        # neither where a knocked cup lies beside the subtask (late righting): it is to be righted, now or next
        for draws, kd, m, first in ((config.stagnation_per_segment, "stagnation", v.memory_stagnation, s),
                                    (config.alarms_per_segment, "alarm", v.memory_accident, s + w)):
            inner = np.arange(first, e - w)
            inner = inner[~knocked[inner]]
            if len(inner) and draws:
                out += [Moment(index, int(f), kd, m, g) for f in rng.choice(inner, min(draws, len(inner)), False)]
    out += [Moment(index, f, "stagnation", v.memory_stagnation, g)
            for f, g in _parked(ep, labels, config.park_stride, v.terminal)]
    return out


class TileRows:
    """A view of cached tiles in sample order (a frame may serve several samples)."""

    def __init__(self, tiles: np.ndarray, rows: np.ndarray) -> None:
        self.tiles, self.rows = tiles, rows

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        return np.asarray(self.tiles[self.rows[idx]])

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class Samples:
    tiles: TileRows  # row i: the tiled views of moments[i]
    moments: list[Moment]

    def __len__(self) -> int:
        return len(self.moments)


def balanced_rows(moments: Sequence[Moment], max_boost: int) -> np.ndarray:
    """Sample rows for one epoch: each (kind, target) group repeated round(median size / its size) times,
    between 1 and ``max_boost``."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, m in enumerate(moments):
        groups.setdefault((m.kind, m.target), []).append(i)
    median = float(np.median([len(g) for g in groups.values()]))
    return np.concatenate([np.tile(np.array(g), int(np.clip(round(median / len(g)), 1, max(1, max_boost))))
                           for g in groups.values()])


def build_samples(ds: DatasetUnion, episodes: Sequence[int], config: BrainTrainConfig, views: ViewSpec,
                  cache_dir: Path, seed: int = 0, progress: bool = True) -> Samples:
    """The samples of ``episodes``, their views decoded once and cached."""
    moments = []
    for e in episodes:
        moments += episode_moments(ds.episode(e), e, config, np.random.default_rng([seed, e]))
    if not moments:
        raise ValueError(f"no decision moments in {ds.root} (labels {config.source!r} missing?)")
    frames = sorted({(m.episode, m.frame) for m in moments})
    row = {f: i for i, f in enumerate(frames)}
    tiles = cached_tiles(ds, frames, views, cache_dir, progress)
    order = [row[(m.episode, m.frame)] for m in moments]
    return Samples(tiles=TileRows(tiles, np.array(order)), moments=moments)
