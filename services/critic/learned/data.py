"""Critic training and evaluation data from recorded LeRobot v3.0 datasets (``trisystem.dataset``).

Segments come from a per-frame subtask column chosen by ``source``: ``"gt"`` reads ``subtask_gt`` (the twin's
truth), ``"auto"`` reads ``subtask_auto`` (the annotation pipeline); both go through ``labels.find_segments``.
Anomaly flags are always ``anomaly_gt``. Frames are decoded once, tiled for the model and cached by the toolkit
(``services.common.learned.tiles``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.common.learned.tiles import ViewSpec, cached_tiles
from services.critic.learned.labels import (
    DEFAULT_LABELS,
    LabelConfig,
    Segment,
    find_segments,
    lmax_per_subtask,
    other_subtask_values,
    segment_labels,
)
from trisystem import vocabulary
from trisystem.dataset.columns import ACCIDENT_FAULTS
from trisystem.dataset.reader import DatasetUnion
from trisystem.progress import ANOMALY_TOKEN, value_to_bin


@dataclass(frozen=True)
class EpisodeLabels:
    """One episode's segments and per-frame targets (text "" and value NaN where a frame has no target)."""

    index: int
    length: int
    segments: tuple[Segment, ...]
    subtask: np.ndarray  # (T,) object: the segment's subtask (what the Critic is asked) or ""
    text: np.ndarray  # (T,) object: the target: bin text, "<aci>" or "" (no target)
    value: np.ndarray  # (T,) float64: V_t (also for <aci> frames), NaN outside segments
    aci: np.ndarray  # (T,) bool: target is <aci>
    anomaly: np.ndarray  # (T,) bool: the recorded anomaly flag
    meta: dict
    extra: tuple[tuple[int, str], ...] = ()  # (frame, subtask): <aci> targets past an anomalous segment's end
    other: Mapping[str, np.ndarray] = field(default_factory=dict)  # subtask -> (T,) V when asked on others' frames


def episode_segments(ds: DatasetUnion, source: str = "gt", config: LabelConfig = DEFAULT_LABELS,
                     episodes: Sequence[int] | None = None) -> dict[int, list[Segment]]:
    """Segments of every (or the listed) episode; the terminal "task completed" is not a subtask to evaluate.

    With ``source="gt"`` the twin's recorded attempt starts (episode metadata ``segments/start``) also cut segments;
    other sources are segmented from their columns alone (the recorded attempts are ground truth), with the twin's
    accidents moved onto their boundaries (``Episode.accident_flags``: on the paper set's automatic labels that leaves
    25 segments shorter than 40 frames of 1342, where the flags as recorded leave 224 of 1535)."""
    terminal = vocabulary.load().terminal
    out = {}
    for i in range(ds.num_episodes) if episodes is None else episodes:
        ep = ds.episode(i)
        subtasks = ["" if s == terminal else str(s) for s in ep.subtask(source)]
        starts = ep.meta.get("segments/start") or [] if source == "gt" else []
        out[i] = find_segments(subtasks, ep.accident_flags(source), episode=i, config=config,
                               boundaries=[int(s) for s in starts],
                               accidents=accident_frames(ep.fault, ep.meta.get("push_frame")))
    return out


def accident_frames(faults: Sequence[str], push_frame: int | None = None) -> list[int]:
    """Frames where an accident starts, as far as the recording pins them: rises of an anomaly-kind fault (a drop,
    the push) and the recorded push frame."""
    out = [f for f, k in enumerate(faults) if k in ACCIDENT_FAULTS and (f == 0 or faults[f - 1] != k)]
    if push_frame is not None and int(push_frame) >= 0:
        out.append(int(push_frame))
    return sorted(set(out))


def label_episodes(ds: DatasetUnion, segments: dict[int, list[Segment]], lmax: dict[str, float],
                   config: LabelConfig = DEFAULT_LABELS) -> list[EpisodeLabels]:
    """Per-frame targets of the episodes in ``segments``, using the training corpus' ``lmax``."""
    out = []
    for i, segs in segments.items():
        ep = ds.episode(i)
        n = ep.length
        subtask = np.full(n, "", dtype=object)
        text = np.full(n, "", dtype=object)
        value = np.full(n, np.nan)
        aci = np.zeros(n, dtype=bool)
        extra: list[tuple[int, str]] = []
        meta = {k: v for k, v in ep.meta.items() if isinstance(v, (str, int, float, bool))}
        meta["timeout_ends"] = _timeout_ends(ep.meta)
        unfinished = _unfinished(segs, meta)
        completed = _completed(segs, meta)
        for seg in segs:
            subtask[seg.start:seg.end] = seg.subtask  # the question asked on these frames, target or not
        for seg in segs:
            if seg.subtask not in lmax or seg is unfinished or seg.end in meta["timeout_ends"]:
                continue  # never seen in training (no value scale), or never completed (no MC return): no target
            for fl in segment_labels(seg, lmax, config, n):
                if fl.frame < seg.end:
                    text[fl.frame], value[fl.frame], aci[fl.frame] = fl.text, fl.value, fl.anomaly
                elif subtask[fl.frame] != seg.subtask:
                    # past the end, unless a retry of the same subtask follows: its frames are its own progress
                    extra.append((fl.frame, fl.subtask))
        other = {g: other_subtask_values(segs, completed, g, n, lm) for g, lm in lmax.items()}
        for f, g in extra:
            other[g][f] = np.nan  # that question's target is <aci>
        out.append(EpisodeLabels(i, n, tuple(segs), subtask, text, value, aci, np.asarray(ep.anomaly, bool), meta,
                                 tuple(extra), other))
    return out


def _timeout_ends(meta: dict) -> list[int]:
    """End frames of attempts the recorder says timed out (twin episode metadata ``segments/*``; none elsewhere)."""
    ends, outcomes = meta.get("segments/end"), meta.get("segments/outcome")
    if not ends or not outcomes:
        return []
    return [int(e) for e, o in zip(ends, outcomes, strict=False) if o == "timeout"]


def _unfinished(segs: Sequence[Segment], meta: dict) -> Segment | None:
    """The last segment of a failed episode when it is not an accident: it timed out, so it has no completion."""
    if meta.get("success") is False and segs and not segs[-1].anomalous:
        return segs[-1]
    return None


def _completed(segs: Sequence[Segment], meta: dict) -> list[Segment]:
    unfinished = _unfinished(segs, meta)
    timeouts = set(meta.get("timeout_ends", []))
    return [s for s in segs if not s.anomalous and s is not unfinished and s.end not in timeouts]


def completed_segments(el: EpisodeLabels) -> list[Segment]:
    """The segments of an episode that ended in completion (not accidents, not timeouts, not the unfinished end)."""
    return _completed(el.segments, el.meta)



def corpus_lmax(ds: DatasetUnion, train: Sequence[int], source: str, config: LabelConfig) -> dict[str, float]:
    """L_max^g over the training episodes."""
    segs = episode_segments(ds, source, config, train)
    return lmax_per_subtask([s for ss in segs.values() for s in ss], config)



@dataclass
class FrameSet:
    """Labeled frames ready for training: tiled images (memory-mapped) and their targets."""

    tiles: np.ndarray  # (M, H, W, 3) uint8, one per distinct frame
    row: np.ndarray  # (N,) int: the tile of each sample (a frame may be asked about several subtasks)
    episode: np.ndarray  # (N,) int
    frame: np.ndarray  # (N,) int
    subtask: list[str]
    text: list[str]
    value: np.ndarray  # (N,) float
    other: np.ndarray  # (N,) bool: a bin target for a subtask that does not run on this frame

    def __len__(self) -> int:
        return len(self.text)

    @property
    def aci(self) -> np.ndarray:
        return np.array([t == ANOMALY_TOKEN for t in self.text], dtype=bool)

    def images(self, samples: np.ndarray) -> np.ndarray:
        """The tiles of the given sample indices, as an in-memory array."""
        return np.asarray(self.tiles[self.row[samples]])


@dataclass(frozen=True)
class Pick:
    """One training sample: frame ``frame`` of episode ``episode`` asked about ``subtask``, with its target;
    ``other``: a bin target from ``EpisodeLabels.other`` (the failed subtask's ``<aci>`` past its end is not)."""

    episode: int
    frame: int
    subtask: str
    text: str
    value: float
    other: bool


def select_frames(labels: Sequence[EpisodeLabels], stride: int, other_stride: int = 0) -> list[Pick]:
    """The samples to train on: every ``stride``-th frame with a bin target, every ``<aci>`` target (they are rare,
    including those past a segment's end), and with ``other_stride`` > 0, every ``other_stride``-th of the frames
    with a bin target also asked about one other subtask that has a target there (drawn per episode, seeded)."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if other_stride < 0:
        raise ValueError(f"other_stride must be >= 0, got {other_stride}")
    out = []
    for el in labels:
        rng = np.random.default_rng(el.index)
        for f in range(el.length):
            if el.text[f] and (f % stride == 0 or el.aci[f]):
                out.append(Pick(el.index, f, str(el.subtask[f]), str(el.text[f]),
                                float(el.value[f]) if not el.aci[f] else float("nan"), False))
            if other_stride and f % other_stride == 0 and el.text[f] and not el.aci[f]:
                asked = [g for g, v in el.other.items() if np.isfinite(v[f])]
                if asked:
                    g = asked[int(rng.integers(len(asked)))]
                    v = float(el.other[g][f])
                    out.append(Pick(el.index, f, g, str(value_to_bin(v)), v, True))
        out.extend(Pick(el.index, f, g, ANOMALY_TOKEN, float("nan"), False) for f, g in el.extra)
    return out


def build_frame_set(ds: DatasetUnion, labels: Sequence[EpisodeLabels], stride: int, recipe: ViewSpec,
                    cache_dir: Path, progress: bool = True, other_stride: int = 0) -> FrameSet:
    """Decode, tile and cache the selected frames (reusing a cache made from the same inputs)."""
    picks = select_frames(labels, stride, other_stride)
    if not picks:
        raise ValueError(f"no labeled frames in {ds.root} (no subtask segments?)")
    frames = sorted({(p.episode, p.frame) for p in picks})
    row_of = {ef: r for r, ef in enumerate(frames)}
    return FrameSet(
        tiles=cached_tiles(ds, frames, recipe, cache_dir, progress),
        row=np.array([row_of[(p.episode, p.frame)] for p in picks]),
        episode=np.array([p.episode for p in picks]),
        frame=np.array([p.frame for p in picks]),
        subtask=[p.subtask for p in picks],
        text=[p.text for p in picks],
        value=np.array([p.value for p in picks]),
        other=np.array([p.other for p in picks], dtype=bool),
    )
