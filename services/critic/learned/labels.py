"""Monte-Carlo progress labels for the Critic (paper §3.3). Pure functions, no I/O.

A *segment* is a maximal run of frames of one episode that carry the same subtask label (from ground truth or from
the annotation pipeline: the caller passes whichever per-frame column it wants, the code path is the same) and the
same anomaly flag. Frames with an empty label (idle, or the terminal "task completed") belong to no segment.

Value of frame t (t = 1..L counts the frames of the segment up to and including this one):

    V_t = max(-1, (t - L) / L_max^g)

so the last frame of a segment is V = 0 (completion) and a segment of at least L_max^g frames starts at V = -1.
L_max^g is the 90th percentile (numpy's linear interpolation) of the lengths of the non-anomalous segments of subtask
g in the training corpus (of all its segments when it has no non-anomalous one).

V is discretized with ``trisystem.progress``: bin b = round((V + 1) * 100), b in 0..100, inverse V = b / 100 - 1.

Anomalies: the recorder flags every frame of an attempt that ended in an accident (``anomaly_gt``; the twin ends such
an attempt a few frames after the accident, ``robot_agent/twin/episode.py``). Segments are therefore maximal runs of
the same (subtask, flag), also cut where the recorder says a new attempt starts: an anomalous attempt followed by
a clean retry of the same subtask are two segments, and so are two accidents in a row.

The paper labels "the final 20 frames of anomalous trajectories" ``<aci>``: the frames where the failure is visible
while the subtask is still the one being executed. Here an anomalous segment's *onset* is the accident's first frame
when the recording pins it (a fault that starts inside the attempt, e.g. a drop or the push), else the start of its
final ``aci_window`` frames (a missed grasp is flagged from the attempt's start, so its moment is unknown). The
``aci_window`` frames from the onset get ``<aci>`` *for this segment's subtask* — also those past the segment's
end (``data.label_episodes`` keeps them unless a retry of the same subtask follows), since the twin moves on to the
next subtask a few frames after an accident while in the runtime the Critic is still being asked about the failed
one. Frames before the onset get no target: the paper defines values only for
valid executions, and those frames look like the valid executions the Critic learns them from.

The runtime also asks about subtasks that are *not* running: right after the Brain names the next subtask the scene
still shows the previous one just finished, and after an early completion the Brain repeats a subtask. A Critic
trained only on the running subtask learns to read progress from the image and ignore the prompt (measured on
held-out frames: mostly the same value for the three pick-and-place prompts). ``other_subtask_values`` gives
those questions the same Monte-Carlo return, counted to the asked subtask's next completion (so mostly V = -1, and 0
for a finished one).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from trisystem.progress import ANOMALY_TOKEN, BINS, bin_to_value, value_to_bin


@dataclass(frozen=True)
class LabelConfig:
    """How labels are made: the ``<aci>`` window, the L_max percentile and the number of bins."""

    aci_window: int = 20
    percentile: float = 90.0
    bins: int = BINS

    def __post_init__(self) -> None:
        if self.aci_window < 1:
            raise ValueError(f"aci_window must be >= 1, got {self.aci_window}")
        if not 0.0 < self.percentile <= 100.0:
            raise ValueError(f"percentile must be in (0, 100], got {self.percentile}")


DEFAULT_LABELS = LabelConfig()


@dataclass(frozen=True)
class Segment:
    """Frames [start, end) of one episode spent on ``subtask``; ``onset``: the accident's first frame, if any;
    ``onset_recorded``: whether the recording pins that frame (else it is the start of the final window)."""

    episode: int
    subtask: str
    start: int
    end: int
    onset: int | None = None
    onset_recorded: bool = False

    @property
    def length(self) -> int:
        return self.end - self.start

    @property
    def anomalous(self) -> bool:
        return self.onset is not None


def find_segments(subtasks: Sequence[str], anomaly: Sequence[bool] | None = None, episode: int = 0,
                  config: LabelConfig = LabelConfig(), boundaries: Iterable[int] = (),
                  accidents: Iterable[int] = ()) -> list[Segment]:
    """The segments of one episode from its per-frame subtask labels and anomaly flags (see the module doc).

    ``boundaries``: frames where a new attempt starts even if label and flag stay the same (the twin records its
    attempts, so two accidents in a row at one subtask stay two segments). ``accidents``: frames where an accident
    is known to start (the onset of the anomalous segment that holds one after its first frame)."""
    known = sorted(set(accidents))
    flags = [False] * len(subtasks) if anomaly is None else [bool(a) for a in anomaly]
    if len(flags) != len(subtasks):
        raise ValueError(f"{len(subtasks)} subtask labels but {len(flags)} anomaly flags")
    cuts = set(boundaries)
    segments: list[Segment] = []
    i = 0
    while i < len(subtasks):
        j = i + 1
        while j < len(subtasks) and subtasks[j] == subtasks[i] and flags[j] == flags[i] and j not in cuts:
            j += 1
        if subtasks[i]:
            onset, recorded = None, False
            if flags[i]:
                hit = next((a for a in known if i < a < j), None)
                onset, recorded = (hit, True) if hit is not None else (max(i, j - config.aci_window), False)
            segments.append(Segment(episode, subtasks[i], i, j, onset, recorded))
        i = j
    return segments


def lmax_per_subtask(segments: Iterable[Segment], config: LabelConfig = LabelConfig()) -> dict[str, float]:
    """L_max^g for every subtask g: the percentile of its non-anomalous segment lengths (all lengths if none)."""
    normal: dict[str, list[int]] = {}
    every: dict[str, list[int]] = {}
    for seg in segments:
        every.setdefault(seg.subtask, []).append(seg.length)
        if not seg.anomalous:
            normal.setdefault(seg.subtask, []).append(seg.length)
    return {g: float(np.percentile(normal.get(g) or lengths, config.percentile)) for g, lengths in every.items()}


def segment_values(length: int, lmax: float) -> np.ndarray:
    """V_t = max(-1, (t - L) / L_max) for t = 1..L, as float64 of shape (L,)."""
    if length < 1:
        raise ValueError(f"segment length must be >= 1, got {length}")
    if not lmax > 0:
        raise ValueError(f"L_max must be > 0, got {lmax}")
    t = np.arange(1, length + 1, dtype=np.float64)
    return np.maximum(-1.0, (t - length) / lmax)


def other_subtask_values(segments: Sequence[Segment], completed: Sequence[Segment], subtask: str, length: int,
                         lmax: float) -> np.ndarray:
    """V of ``subtask`` on the frames where *another* subtask runs: the Critic asked about a subtask that is not
    the one being executed (the Brain just moved on, or repeats a finished one). The same Monte-Carlo return,
    counted to that subtask's next completion ``c`` in this episode (its last frame c - 1):
    V = max(-1, (f - (c - 1)) / L_max); 0 once it is completed and never attempted again; NaN (no target) where the
    episode does not say (it is never completed after f, or a later attempt never completes), on frames that run
    ``subtask`` itself and on frames of no segment. ``completed``: the segments that ended in completion."""
    if not lmax > 0:
        raise ValueError(f"L_max must be > 0, got {lmax}")
    out = np.full(length, np.nan)
    last_frames = np.array(sorted(s.end - 1 for s in completed if s.subtask == subtask), dtype=np.int64)
    if not len(last_frames):
        return out  # never completed here: no frame has a target
    last_attempt = max(s.start for s in segments if s.subtask == subtask)
    finished = last_frames[-1] >= last_attempt  # no attempt after its last completion: done for good
    for seg in segments:
        if seg.subtask == subtask:
            continue
        f = np.arange(seg.start, min(seg.end, length))
        k = np.searchsorted(last_frames, f, side="right")  # its next completion, if any
        ahead = k < len(last_frames)
        out[f[ahead]] = np.maximum(-1.0, (f[ahead] - last_frames[k[ahead]]) / lmax)
        if finished:
            out[f[~ahead]] = 0.0
    return out


def aci_frames(segment: Segment, episode_length: int, config: LabelConfig = LabelConfig()) -> range:
    """The frames that get ``<aci>`` for ``segment``'s subtask: ``aci_window`` frames from the onset (empty for a
    segment without an accident), clipped to the episode."""
    if segment.onset is None:
        return range(0)
    return range(segment.onset, min(episode_length, segment.onset + config.aci_window))


@dataclass(frozen=True)
class FrameLabel:
    """The training target of one frame: its bin text (or ``<aci>``) and the value V behind it."""

    frame: int
    subtask: str
    text: str
    value: float
    anomaly: bool


def segment_labels(segment: Segment, lmax: Mapping[str, float], config: LabelConfig = LabelConfig(),
                   episode_length: int | None = None) -> list[FrameLabel]:
    """The targets for ``segment``'s subtask: a bin on every frame of a valid segment, ``<aci>`` on the window of
    an anomalous one (possibly reaching past its end, up to ``episode_length``); ``KeyError`` when ``lmax`` lacks
    the subtask."""
    if segment.subtask not in lmax:
        raise KeyError(f"no L_max for subtask {segment.subtask!r}; known: {sorted(lmax)}")
    if segment.onset is None:
        values = segment_values(segment.length, lmax[segment.subtask])
        return [FrameLabel(segment.start + k, segment.subtask, str(value_to_bin(v, config.bins)), float(v), False)
                for k, v in enumerate(values)]
    n = segment.end if episode_length is None else episode_length
    return [FrameLabel(f, segment.subtask, ANOMALY_TOKEN, float("nan"), True) for f in aci_frames(segment, n, config)]


def target_value(text: str, bins: int = BINS) -> float | None:
    """The value a target text stands for (None for ``<aci>``); ``ValueError`` for any other text."""
    if text == ANOMALY_TOKEN:
        return None
    if not text.isdigit():
        raise ValueError(f"not a bin or {ANOMALY_TOKEN}: {text!r}")
    return bin_to_value(int(text), bins)
