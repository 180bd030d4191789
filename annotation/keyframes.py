"""Keyframe proposal from kinematics (paper §3.5, first stage).

Candidates are the Ramer-Douglas-Peucker waypoints of each end-effector path plus the gripper's open/close
transitions; a greedy proximity filter then enforces a minimum gap between consecutive keyframes.

Units: positions in metres, time in frames. RDP runs on the space-time curve (x, y, z, s * t) with
``s = time_scale`` metres per frame, because a pure spatial path collapses a pause into one point and so
cannot mark the moment an arm starts or stops moving, which is where one subtask hands over to the next.

RDP is written here rather than taken from PyPI: ``simplification`` (Rust) handles 2-D coordinates only
(a 3-D input comes back with nearly every point kept), and ``rdp`` computes distances with ``np.cross``,
which does not exist in four dimensions, and is unmaintained since 2016.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Candidate priorities for the proximity filter: a gripper transition says more than a bend in the path.
PRIORITY_RDP = 0
PRIORITY_GRIPPER = 1
PRIORITY_END = 2


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframe proposal parameters (paper defaults where the paper gives one)."""

    epsilon: float = 0.03  # RDP distance threshold, metres of space-time deviation
    time_scale: float = 0.002  # metres per frame in the space-time curve (0.04 m/s at 20 Hz)
    min_gap: int = 30  # frames between consecutive keyframes (paper: Δt ≥ 30)
    grip_close_below: float = 0.35  # normalized opening below which the gripper counts as closed
    grip_open_above: float = 0.65  # and above which as open: the band between is hysteresis


@dataclass(frozen=True)
class Candidate:
    """A keyframe candidate: frame index, why it was proposed, and its filter priority."""

    frame: int
    source: str  # "rdp:<arm>", "close:<arm>", "open:<arm>", "start", "end"
    priority: int


def rdp_waypoints(path: np.ndarray, epsilon: float, time_scale: float = 0.0) -> np.ndarray:
    """Indices of the RDP waypoints of a (T, 3) path, both ends included.

    With ``time_scale`` > 0 the curve is (x, y, z, time_scale * t) so pauses leave corners.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"path must be (T, 3), got {path.shape}")
    if len(path) < 2:
        return np.arange(len(path))
    if not np.isfinite(path).all():
        raise ValueError("path contains NaN or inf")
    if epsilon <= 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    curve = path
    if time_scale > 0:
        curve = np.column_stack([path, time_scale * np.arange(len(path))])
    keep = np.zeros(len(curve), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(curve) - 1)]
    while stack:  # iterative, so long episodes cannot hit the recursion limit
        lo, hi = stack.pop()
        if hi - lo < 2:
            continue
        d = _distance_to_segment(curve[lo + 1:hi], curve[lo], curve[hi])
        i = int(np.argmax(d))
        if d[i] > epsilon:
            keep[lo + 1 + i] = True
            stack += [(lo, lo + 1 + i), (lo + 1 + i, hi)]
    return np.flatnonzero(keep)


def _distance_to_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point to the segment a-b, in any dimension."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(points)) if denom == 0 else np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def gripper_events(opening: np.ndarray, close_below: float, open_above: float) -> list[tuple[int, str]]:
    """Open<->close transitions of a normalized gripper signal, with hysteresis so chatter is one event.

    The state starts from the first sample (open if above the band's middle) and only flips when the signal
    crosses the far edge of the band.
    """
    if not close_below < open_above:
        raise ValueError(f"close_below ({close_below}) must be < open_above ({open_above})")
    g = np.asarray(opening, dtype=np.float64)
    if len(g) == 0:
        return []
    closed = g[0] < (close_below + open_above) / 2
    events = []
    for t, v in enumerate(g):
        if not closed and v < close_below:
            closed = True
            events.append((t, "close"))
        elif closed and v > open_above:
            closed = False
            events.append((t, "open"))
    return events


def min_gap_filter(candidates: list[Candidate], min_gap: int) -> list[Candidate]:
    """Greedy proximity filter: take candidates by priority (then time) and keep one only if it lies at least
    ``min_gap`` frames from every kept one. Returns the kept ones in time order."""
    kept: list[Candidate] = []
    for c in sorted(candidates, key=lambda c: (-c.priority, c.frame)):
        if all(abs(c.frame - k.frame) >= min_gap for k in kept):
            kept.append(c)
    return sorted(kept, key=lambda c: c.frame)


def propose_keyframes(ee_paths: dict[str, np.ndarray], grippers: dict[str, np.ndarray],
                      config: KeyframeConfig = KeyframeConfig()) -> list[Candidate]:
    """Keyframes of one episode from each arm's (T, 3) end-effector path and (T,) normalized gripper opening."""
    lengths = {len(p) for p in ee_paths.values()} | {len(g) for g in grippers.values()}
    if len(lengths) != 1:
        raise ValueError(f"paths and gripper signals must have one length, got {sorted(lengths)}")
    (n,) = lengths
    candidates = [Candidate(0, "start", PRIORITY_END), Candidate(n - 1, "end", PRIORITY_END)]
    for arm, path in ee_paths.items():
        candidates += [Candidate(int(i), f"rdp:{arm}", PRIORITY_RDP)
                       for i in rdp_waypoints(path, config.epsilon, config.time_scale)[1:-1]]
    for arm, g in grippers.items():
        candidates += [Candidate(t, f"{kind}:{arm}", PRIORITY_GRIPPER)
                       for t, kind in gripper_events(g, config.grip_close_below, config.grip_open_above)]
    return min_gap_filter(candidates, config.min_gap)
