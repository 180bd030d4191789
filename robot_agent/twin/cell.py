"""The ALOHA cell as an environment, whatever the task's objects: the 14-D joint-position action held for one
50 ms control period, the 14-D proprio state and the three cameras. ``TablewareEnv`` and ``TidyDeskEnv`` add their
objects, layouts and truth on top."""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_agent.robot import RobotSpec  # noqa: E402
from robot_agent.twin import scene  # noqa: E402
from trisystem.observation import PrivilegedTruth, RobotObservation  # noqa: E402


def _release_gl_context() -> None:
    """Detach the EGL context from this thread, so another thread (the agent's capture thread) may render next.

    An EGL context can be current in one thread at a time; MuJoCo's renderer makes it current on every render.
    """
    if os.environ.get("MUJOCO_GL") != "egl":
        return
    from mujoco import egl
    from OpenGL import EGL

    if egl.EGL_DISPLAY is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)


def validate_action(action: np.ndarray, spec: RobotSpec) -> np.ndarray:
    """The action as float64 (14,); ``ValueError`` naming what is wrong (dtype, shape, NaN/inf)."""
    a = np.asarray(action)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"action dtype {a.dtype} is not numeric")
    if a.shape != (spec.action_dim,):
        raise ValueError(f"action has shape {a.shape}, ({spec.action_dim},) expected")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        names = [spec.joint_names[i] for i in np.flatnonzero(bad)]
        raise ValueError(f"action holds NaN or inf at {names}")
    return a


class ArmCell:
    """The arms and cameras of a built cell model; subclasses lay out an episode (setting ``layout``, ``_t0``) and
    say what the privileged truth is."""

    config: Any  # the subclass's config: ``image_size`` and ``render`` are read here
    layout: Any = None  # None until the first reset

    def __init__(self, model: mujoco.MjModel, image_size: int, physics_dt: float) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.idx = scene.Indices.of(model)
        self.spec: RobotSpec = scene.robot_spec(model, image_size)
        self.n_substeps = int(round(1.0 / (scene.CONTROL_HZ * physics_dt)))
        self._renderer: mujoco.Renderer | None = None
        self._t0 = 0.0
        self.steps = 0

    @property
    def sim_time(self) -> float:
        """Seconds since the episode's start."""
        return float(self.data.time - self._t0)

    def _set_joint_targets(self, action: np.ndarray, qpos_too: bool = False) -> None:
        d, idx = self.data, self.idx
        for k, arm in enumerate(scene.ARMS):
            a = action[7 * k:7 * k + 7]
            d.ctrl[idx.arm_ctrl[arm]] = a[:6]
            f = scene.gripper_to_finger(a[6])
            d.ctrl[idx.finger_ctrl[arm][0]] = f
            d.ctrl[idx.finger_ctrl[arm][1]] = -f
            if qpos_too:
                d.qpos[idx.arm_qpos[arm]] = a[:6]
                d.qpos[idx.finger_qpos[arm][0]] = f
                d.qpos[idx.finger_qpos[arm][1]] = -f

    def _before_substep(self) -> None:
        """What the task does to the scene before each physics step (nothing here)."""

    def step(self, action: np.ndarray) -> None:
        """Hold joint-position target ``action`` (14,) for one control period (50 ms).

        ``ValueError`` (nothing changes) for a wrong shape or dtype, NaN or inf. Finite targets are clipped to
        the joint limits, as the servos would.
        """
        if self.layout is None:
            raise RuntimeError("reset(scenario, seed) before step()")
        a = validate_action(action, self.spec)
        self._set_joint_targets(np.clip(a, self.spec.lower, self.spec.upper))
        m, d = self.model, self.data
        for _ in range(self.n_substeps):
            self._before_substep()
            mujoco.mj_step(m, d)
        self.steps += 1

    def state(self) -> np.ndarray:
        """The 14-D proprio state (float32)."""
        d, idx = self.data, self.idx
        out = np.empty(14, dtype=np.float32)
        for k, arm in enumerate(scene.ARMS):
            out[7 * k:7 * k + 6] = d.qpos[idx.arm_qpos[arm]]
            out[7 * k + 6] = scene.finger_to_gripper(d.qpos[idx.finger_qpos[arm][0]])
        return out

    def truth(self) -> PrivilegedTruth:
        """The privileged truth now (the task's)."""
        raise NotImplementedError

    def render(self, data: mujoco.MjData | None = None) -> dict[str, np.ndarray]:
        """The three camera frames (H x W x 3 uint8) of ``data`` (default: the live simulation state)."""
        if self._renderer is None:
            s = self.config.image_size
            self._renderer = mujoco.Renderer(self.model, s, s)
        out = {}
        try:
            for cam in self.spec.cameras:
                self._renderer.update_scene(self.data if data is None else data, camera=cam)
                out[cam] = self._renderer.render().copy()
        finally:
            _release_gl_context()
        return out

    def observe(self) -> RobotObservation:
        """Camera frames (if rendering is on), proprio state and privileged truth."""
        images = self.render() if self.config.render else {}
        return RobotObservation(images=images, state=self.state(), privileged=self.truth())

    def grasp_sites(self) -> dict[str, np.ndarray]:
        """World position of each arm's grasp centre (between the finger pads)."""
        return {arm: self.data.site(f"{arm}_grasp").xpos.copy() for arm in scene.ARMS}

    def close(self) -> None:
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            _release_gl_context()
