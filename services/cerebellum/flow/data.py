"""Training samples of the flow policy from recorded demonstrations (``trisystem.dataset``).

A sample is a frame t of an episode: its tiled views, its state, its prompt and the demonstrated chunk
actions[t:t+H] (held at the last action past the episode's end, where the robot stays). Frames are left out where
the demonstration is not one to imitate: attempts flagged as accidents (``anomaly_gt``), attempts the expert did not
complete before the episode's end (outcome ``timeout``: e.g. an episode whose large bowl went off the table and
stayed there until the time limit), and frames of an injected fault (a missed grasp, a drop, a hesitation, jitter)
or of a learned policy before the expert took over (whose chunks would reach into them too); with ``left_arm_bowls``
off, also the bowl attempts the left arm served (the twin's recorded attempts, ``segments/arm``). The prompt is the
frame's subtask label (``subtask_auto`` by default, the paper's; ``gt`` when named), its arm-explicit phrasing as
recorded for that attempt, or the global instruction (the Single baseline).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.cerebellum.flow.config import FlowConfig
from services.common.learned.tiles import cached_tiles
from trisystem import vocabulary
from trisystem.dataset.columns import ENVIRONMENT_KEY, PARK_FAULT, POLICY_FAULT
from trisystem.dataset.reader import DatasetUnion, Episode

# injected faults, a learned policy's frames and parked arms: their actions are not the skill
FAULTY = frozenset({"missed_grasp", "drop", "hesitation", "jitter", POLICY_FAULT, PARK_FAULT})
TIMED_OUT = "timeout"  # a recorded attempt's outcome when the episode ended before it did


@dataclass
class Samples:
    """Samples ready for training: tiled views (memory-mapped, one per sample) and their inputs and targets."""

    tiles: np.ndarray  # (N, V, n*V, 3) uint8
    episode: np.ndarray  # (N,) int
    frame: np.ndarray  # (N,) int
    prompt: list[str]
    state: np.ndarray  # (N, S) float32
    chunk: np.ndarray  # (N, H, A) float32, absolute joint targets
    poses: np.ndarray | None = None  # (N, E) float32, the recording's environment state, when the trainer wants it

    def __len__(self) -> int:
        return len(self.prompt)


def _attempt_of(ep: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: the recorded attempt's arm, arm-explicit phrasing and outcome ("" outside an attempt, or where
    the recording predates them)."""
    meta = ep.meta
    starts, ends = meta.get("segments/start") or [], meta.get("segments/end") or []
    arms = meta.get("segments/arm") or [""] * len(starts)
    phrasings = meta.get("segments/subtask_explicit") or [""] * len(starts)
    outcomes = meta.get("segments/outcome") or [""] * len(starts)
    arm, explicit, outcome = (np.full(ep.length, "", dtype=object) for _ in range(3))
    for s, e, a, x, o in zip(starts, ends, arms, phrasings, outcomes, strict=True):
        arm[s:e], explicit[s:e], outcome[s:e] = a, x, o
    return arm, explicit, outcome


def frame_prompts(ep: Episode, config: FlowConfig) -> np.ndarray:
    """The prompt of every frame of ``ep`` that is a sample, "" for the frames left out."""
    tc = config.train
    out = np.full(ep.length, "", dtype=object)
    vocab = vocabulary.load()
    labels = ep.subtask(tc.source)
    arm, explicit, outcome = _attempt_of(ep)
    # a frame whose chunk would reach into frames a policy drove or the arms parked is left out too: its targets are
    # not the expert's skill
    foreign = np.concatenate([[0], np.cumsum(np.isin(np.asarray(ep.fault, dtype=str), (POLICY_FAULT, PARK_FAULT)))])
    for t in range(ep.length):
        label = str(labels[t])
        if (not label or label == vocab.terminal or ep.anomaly[t] or str(ep.fault[t]) in FAULTY
                or outcome[t] == TIMED_OUT):
            continue
        if foreign[min(t + config.horizon, ep.length)] > foreign[t]:
            continue
        base = vocab.base_of(label)
        if not tc.left_arm_bowls and base.object.endswith("bowl") and arm[t] == "left":
            continue
        if tc.phrasing == "instruction":
            out[t] = vocab.instruction
        elif tc.phrasing == "arm_explicit":
            # the recorded attempt's phrasing, where the label names the same subtask
            if explicit[t] and vocab.base_of(str(explicit[t])).text == base.text:
                out[t] = explicit[t]
        else:
            out[t] = label
    return out


def chunks_at(actions: np.ndarray, frames: np.ndarray, horizon: int) -> np.ndarray:
    """actions[t : t + H] for each t in ``frames``, the last action repeated past the end: (N, H, A)."""
    idx = np.minimum(frames[:, None] + np.arange(horizon)[None, :], len(actions) - 1)
    return actions[idx].astype(np.float32)


def build_samples(ds: DatasetUnion, episodes: Sequence[int], config: FlowConfig, cache_dir: Path,
                  progress: bool = True, stride: int | None = None) -> Samples:
    """The samples of ``episodes`` (every ``stride``-th kept frame, default the recipe's), views decoded once and
    cached; with the recipe's ``pose_loss``, the objects' poses too (``ValueError`` if the recording has none)."""
    step = stride or config.train.frame_stride
    picks: list[tuple[int, int]] = []
    prompts: list[str] = []
    states, chunks, poses = [], [], []
    for e in episodes:
        ep = ds.episode(e)
        p = frame_prompts(ep, config)
        frames = np.array([t for t in range(0, ep.length, step) if p[t]], dtype=int)
        if not len(frames):
            continue
        picks += [(e, int(t)) for t in frames]
        prompts += [str(p[t]) for t in frames]
        states.append(ep.state[frames].astype(np.float32))
        chunks.append(chunks_at(ep.action, frames, config.horizon))
        if config.train.pose_loss > 0:
            if ENVIRONMENT_KEY not in ep.columns:
                raise ValueError(f"pose_loss needs the objects' poses, but episode {e} of {ds.root} has no "
                                 f"{ENVIRONMENT_KEY} column; record the data again (make data)")
            poses.append(ep.columns[ENVIRONMENT_KEY][frames].astype(np.float32))
    if not picks:
        raise ValueError(f"no demonstration frames to train on in {ds.root} (labels {config.train.source!r})")
    return Samples(tiles=cached_tiles(ds, picks, config.views, cache_dir, progress),
                   episode=np.array([e for e, _ in picks]), frame=np.array([t for _, t in picks]), prompt=prompts,
                   state=np.concatenate(states), chunk=np.concatenate(chunks),
                   poses=np.concatenate(poses) if poses else None)
