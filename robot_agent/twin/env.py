"""The tableware twin as an environment: reset to a scenario layout, step one 50 ms control period, observe.

Action and state are 14-D: per arm (left, then right) six joint positions (rad) and the normalized gripper
(0 closed, 1 open; see ``scene.gripper_to_finger``). One ``step`` holds the joint-position target for 25 physics
steps of 2 ms. Observations carry the three camera frames (when rendering is on), the proprio state and the
privileged truth (object poses, task truth) — the latter only for oracles, metrics and tests.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_agent.robot import RobotSpec  # noqa: E402
from robot_agent.twin import scene, task  # noqa: E402
from robot_agent.twin.scenarios import Layout, LayoutOptions, Push, generate  # noqa: E402
from robot_agent.twin.tableware import OBJECTS, height  # noqa: E402
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation

SETTLE_S = 0.3


@dataclass
class TwinConfig:
    """Twin options. ``cups_right_only`` is the collection restriction (cups served by the right arm)."""

    image_size: int = 224
    render: bool = True
    cups_right_only: bool = False
    push: bool = True  # whether Fallen's push happens (off only for tests of the layout itself)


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


class TablewareEnv:
    """The MuJoCo twin of the bimanual ALOHA tableware cell."""

    def __init__(self, config: TwinConfig | None = None) -> None:
        self.config = config or TwinConfig()
        if self.config.image_size <= 0:
            raise ValueError(f"image_size must be positive, got {self.config.image_size}")
        self.model = scene.build_model(scene.SceneConfig(image_size=self.config.image_size))
        self.data = mujoco.MjData(self.model)
        self.idx = scene.Indices.of(self.model)
        self.spec: RobotSpec = scene.robot_spec(self.model, self.config.image_size)
        self.n_substeps = int(round(1.0 / (scene.CONTROL_HZ * scene.PHYSICS_DT)))
        self._renderer: mujoco.Renderer | None = None
        self._obj_qpos = {n: self.model.joint(f"{n}/free").qposadr[0] for n in OBJECTS}
        self._obj_body = {n: self.model.body(n).id for n in OBJECTS}
        self.layout: Layout | None = None
        self.scenario = ""
        self.push_started_at: float | None = None  # sim time at which the push began
        self._push_until = -1.0
        self._t0 = 0.0
        self.steps = 0

    # ---- episode --------------------------------------------------------------------------------------------
    def reset(self, scenario: str, seed: int) -> RobotObservation:
        """Lay out ``scenario``'s seeded layout with the arms at home and let the objects settle."""
        layout = generate(scenario, seed, LayoutOptions(cups_right_only=self.config.cups_right_only))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._set_joint_targets(self.spec.home, qpos_too=True)
        for name, (x, y, yaw) in layout.poses.items():
            a = self._obj_qpos[name]
            d.qpos[a:a + 3] = (x, y, 0.0005)
            d.qpos[a + 3:a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        mujoco.mj_forward(m, d)
        for _ in range(int(SETTLE_S / scene.PHYSICS_DT)):
            mujoco.mj_step(m, d)
        self.layout = layout
        self.scenario = scenario
        self.push_started_at = None
        self._push_until = -1.0
        self._t0 = float(d.time)
        self.steps = 0
        return self.observe()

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

    def step(self, action: np.ndarray) -> None:
        """Hold joint-position target ``action`` (14,) for one control period (50 ms).

        ``ValueError`` (nothing changes) for a wrong shape or dtype, NaN or inf. Finite targets are clipped to
        the joint limits, as the servos would.
        """
        if self.layout is None:
            raise RuntimeError("reset(scenario, seed) before step()")
        a = validate_action(action, self.spec)
        a = np.clip(a, self.spec.lower, self.spec.upper)
        self._set_joint_targets(a)
        m, d = self.model, self.data
        for _ in range(self.n_substeps):
            self._apply_push()
            mujoco.mj_step(m, d)
        self.steps += 1

    # ---- the push of "fallen" ------------------------------------------------------------------------------
    def _cup_free(self, cup: str) -> bool:
        """The cup stands on the table, upright, with no gripper near it (it is not being handled)."""
        pose = self.object_pose(cup)
        if pose[2] > 0.01 or task.tilt_of(pose[3:]) > math.radians(10):
            return False
        centre = pose[:3] + np.array([0.0, 0.0, 0.5 * height(cup)])
        return all(np.linalg.norm(self.data.site(f"{arm}_grasp").xpos - centre) > 0.12 for arm in scene.ARMS)

    def _apply_push(self) -> None:
        push: Push | None = self.layout.push if self.layout is not None else None
        d = self.data
        body = None
        if push is not None and self.config.push:
            body = self._obj_body[push.cup]
            if self.push_started_at is None and self.sim_time >= push.time and self._cup_free(push.cup):
                self.push_started_at = self.sim_time
                self._push_until = self.sim_time + push.duration
        if body is None:
            return
        if self.sim_time < self._push_until:
            f = push.force * np.array([math.cos(push.direction), math.sin(push.direction), 0.0])
            top = d.xpos[body] + d.xmat[body].reshape(3, 3) @ np.array([0, 0, height(push.cup)])
            d.xfrc_applied[body, :3] = f
            d.xfrc_applied[body, 3:] = np.cross(top - d.xipos[body], f)
        else:
            d.xfrc_applied[body] = 0.0

    # ---- observation -------------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """The 14-D proprio state (float32)."""
        d, idx = self.data, self.idx
        out = np.empty(14, dtype=np.float32)
        for k, arm in enumerate(scene.ARMS):
            out[7 * k:7 * k + 6] = d.qpos[idx.arm_qpos[arm]]
            out[7 * k + 6] = scene.finger_to_gripper(d.qpos[idx.finger_qpos[arm][0]])
        return out

    def object_pose(self, name: str) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) of an object's body frame (its bottom centre)."""
        a = self._obj_qpos[name]
        return self.data.qpos[a:a + 7].copy()

    def truth(self) -> PrivilegedTruth:
        """Privileged truth now: object poses and the task's state derived from them."""
        objects = tuple(ObjectPose(n, tuple(float(v) for v in self.object_pose(n)[:3]),
                                   tuple(float(v) for v in self.object_pose(n)[3:])) for n in OBJECTS)
        raw = PrivilegedTruth(scenario=self.scenario, objects=objects, sim_time=self.sim_time,
                              push_time=self.push_started_at)
        return task.annotate(raw)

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
