"""Small geometric helpers shared by the task truth, the layouts and the expert: tilt, reach, quaternions."""

from __future__ import annotations

import math

import numpy as np

from robot_agent.twin.scene import ARM_BASES, ARMS

__all__ = ["ARMS", "REACH_MAX", "REACH_MIN", "reaches", "reachable_by_any", "tilt", "up_axis", "yaw_of",
           "horizontal_distance"]

# Horizontal distance from an arm's base at which a top-down grasp near the table is comfortable (m).
REACH_MIN = 0.15
REACH_MAX = 0.54


def base_xy(arm: str) -> np.ndarray:
    return np.array(ARM_BASES[arm][:2])


def reaches(arm: str, xy: np.ndarray, pad: float = 0.0) -> bool:
    """Whether ``arm`` reaches every point within ``pad`` of ``xy`` (horizontal) with a top-down grasp."""
    d = float(np.linalg.norm(np.asarray(xy, dtype=float)[:2] - base_xy(arm)))
    return d + pad <= REACH_MAX and d - pad >= REACH_MIN


def reachable_by_any(xy: np.ndarray, pad: float = 0.0) -> bool:
    return any(reaches(arm, xy, pad) for arm in ARMS)


def reach_margin(arm: str, xy: np.ndarray) -> float:
    """How far inside the reach annulus ``xy`` lies (negative: outside)."""
    d = float(np.linalg.norm(np.asarray(xy, dtype=float)[:2] - base_xy(arm)))
    return min(REACH_MAX - d, d - REACH_MIN)


def up_axis(quat: np.ndarray) -> np.ndarray:
    """The body's z axis in the world frame, from a (w, x, y, z) quaternion."""
    w, x, y, z = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def tilt(quat: np.ndarray) -> float:
    """Angle (rad) between the body's z axis and the world's vertical."""
    w, x, y, _ = quat
    return math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y))))


def yaw_of(quat: np.ndarray) -> float:
    """Heading (rad) of the body's x axis projected on the table."""
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def horizontal_distance(a: np.ndarray, b: np.ndarray) -> float:
    return math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1]))
