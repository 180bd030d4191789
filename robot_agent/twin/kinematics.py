"""Forward kinematics of the two arms from a 14-D state, on an arms-only model (no objects, no cameras)."""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from robot_agent.twin import scene


@dataclass(frozen=True)
class GraspFrame:
    """Where an arm's grasp centre is (world, m) and its orientation (3x3, columns = gripper x, y, z axes)."""

    position: np.ndarray
    rotation: np.ndarray
    gripper: float  # normalized opening from the state


@functools.cache
def arms_model() -> mujoco.MjModel:
    """The arms-only model (same bases and joints as the scene)."""
    return scene.build_model(scene.SceneConfig(with_objects=False))


_local = threading.local()


def _data() -> tuple[mujoco.MjModel, mujoco.MjData, scene.Indices]:
    if not hasattr(_local, "data"):
        m = arms_model()
        _local.data = (m, mujoco.MjData(m), scene.Indices.of(m))
    return _local.data


def set_state(model: mujoco.MjModel, data: mujoco.MjData, idx: scene.Indices, state: np.ndarray) -> None:
    """Write a 14-D state into an arms-only model's qpos."""
    for k, arm in enumerate(scene.ARMS):
        data.qpos[idx.arm_qpos[arm]] = state[7 * k:7 * k + 6]
        f = scene.gripper_to_finger(float(state[7 * k + 6]))
        data.qpos[idx.finger_qpos[arm][0]] = f
        data.qpos[idx.finger_qpos[arm][1]] = -f


def grasp_frames(state: np.ndarray) -> dict[str, GraspFrame]:
    """Each arm's grasp frame for ``state`` (14,)."""
    m, d, idx = _data()
    set_state(m, d, idx, np.asarray(state, dtype=np.float64))
    mujoco.mj_kinematics(m, d)
    out = {}
    for k, arm in enumerate(scene.ARMS):
        s = d.site(f"{arm}_grasp")
        out[arm] = GraspFrame(s.xpos.copy(), s.xmat.reshape(3, 3).copy(), float(state[7 * k + 6]))
    return out
