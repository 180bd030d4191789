"""End-effector trajectories from recorded joint states, by forward kinematics of the twin's robot model."""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set first)

from robot_agent.twin import scene  # noqa: E402


class EndEffectorFK:
    """Grasp-site positions of both arms for 14-D joint states (6 joints + gripper per arm)."""

    def __init__(self) -> None:
        self.model = scene.build_model(scene.SceneConfig(with_objects=False))
        self.data = mujoco.MjData(self.model)
        self.index = scene.Indices.of(self.model)
        self.sites = {arm: self.model.site(f"{arm}_grasp").id for arm in scene.ARMS}

    def __call__(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """(T, 14) states -> {arm: (T, 3) grasp-site positions in metres, world frame}."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != 2 * (len(scene.ARM_JOINTS) + 1):
            raise ValueError(f"states must be (T, 14), got {states.shape}")
        out = {arm: np.zeros((len(states), 3)) for arm in scene.ARMS}
        n = len(scene.ARM_JOINTS) + 1
        for t, s in enumerate(states):
            for k, arm in enumerate(scene.ARMS):
                self.data.qpos[self.index.arm_qpos[arm]] = s[k * n:k * n + 6]
            mujoco.mj_kinematics(self.model, self.data)
            for arm in scene.ARMS:
                out[arm][t] = self.data.site_xpos[self.sites[arm]]
        return out


def grippers(states: np.ndarray) -> dict[str, np.ndarray]:
    """The normalized gripper opening of each arm, (T,) each."""
    n = len(scene.ARM_JOINTS) + 1
    return {arm: np.asarray(states)[:, k * n + 6] for k, arm in enumerate(scene.ARMS)}
