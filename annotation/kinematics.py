"""End-effector trajectories from recorded joint states, by the twin's forward kinematics."""

from __future__ import annotations

import numpy as np

from robot_agent.twin import scene
from robot_agent.twin.kinematics import grasp_frames

STATE_DIM = 2 * (len(scene.ARM_JOINTS) + 1)


def _check(states: np.ndarray) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != STATE_DIM:
        raise ValueError(f"states must be (T, {STATE_DIM}), got {states.shape}")
    return states


def ee_paths(states: np.ndarray) -> dict[str, np.ndarray]:
    """(T, 14) states -> {arm: (T, 3) grasp-centre positions in metres, world frame}."""
    frames = [grasp_frames(s) for s in _check(states)]
    return {arm: np.array([f[arm].position for f in frames]).reshape(-1, 3) for arm in scene.ARMS}


def grippers(states: np.ndarray) -> dict[str, np.ndarray]:
    """The normalized gripper opening of each arm, (T,) each."""
    n = len(scene.ARM_JOINTS) + 1
    return {arm: _check(states)[:, k * n + 6] for k, arm in enumerate(scene.ARMS)}
