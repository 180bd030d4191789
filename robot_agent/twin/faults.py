"""Faults the scripted expert can inject so recordings hold anomalous and noisy segments.

Anomalies (the segment ends in an accident; the Critic should answer ``<aci>``): a missed grasp (the gripper closes
beside the object) and a drop (the gripper opens while lifting). Noise (the segment still succeeds): hesitation
pauses and joint jitter. *Fallen*'s push is not an expert fault but is labelled the same way ("push").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAULT_KINDS = ("missed_grasp", "drop", "hesitation", "jitter")
# Which recorded kinds are accidents is the dataset's (trisystem.dataset.columns.ACCIDENT_FAULTS); "knocked_over" is a
# cup the robot itself tipped over (not injected; labelled when it happens).
NO_FAULT = ""


def check_rate(what: str, rate: float) -> None:
    """``ValueError`` naming ``what`` unless 0 <= rate <= 1 (a probability per attempt)."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"{what} must be in [0, 1], got {rate}")


def check_frames(what: str, frames: tuple[int, int]) -> None:
    """``ValueError`` naming ``what`` unless ``frames`` is a range 1 <= lo <= hi to draw a frame count from."""
    lo, hi = frames
    if not 1 <= lo <= hi:
        raise ValueError(f"{what} must be a range 1 <= lo <= hi, got {frames}")


def draw_frames(frames: tuple[int, int], rng: np.random.Generator) -> int:
    """A frame count drawn uniformly from the range ``frames`` (both ends included)."""
    lo, hi = frames
    return int(rng.integers(lo, hi + 1))


@dataclass(frozen=True)
class FaultConfig:
    """``rate``: probability that a subtask's first attempt gets a fault; ``kinds``: which faults may occur."""

    rate: float = 0.3
    kinds: tuple[str, ...] = FAULT_KINDS
    jitter_std: float = 0.006  # rad, on the arm joints
    hesitation_frames: tuple[int, int] = (10, 30)

    def __post_init__(self) -> None:
        check_rate("fault rate", self.rate)
        check_frames("hesitation frames", self.hesitation_frames)
        unknown = [k for k in self.kinds if k not in FAULT_KINDS]
        if unknown:
            raise ValueError(f"unknown fault kinds {unknown}; known: {FAULT_KINDS}")


def draw_fault(config: FaultConfig | None, rng: np.random.Generator, grasp_possible: bool) -> str:
    """The fault for a subtask's first attempt ("" for none). Grasp faults need an object not yet held."""
    if config is None or not config.kinds or rng.uniform() >= config.rate:
        return NO_FAULT
    kinds = [k for k in config.kinds if grasp_possible or k not in ("missed_grasp", "drop")]
    if not kinds:
        return NO_FAULT
    return str(kinds[int(rng.integers(0, len(kinds)))])
