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

from robot_agent.twin import scene, task  # noqa: E402
from robot_agent.twin.cell import ArmCell  # noqa: E402
from robot_agent.twin.scenarios import Layout, LayoutOptions, Push, generate  # noqa: E402
from robot_agent.twin.tableware import OBJECTS, height  # noqa: E402
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation

SETTLE_S = 0.3
# What a recording keeps of the world (``DatasetConfig.environment_names``): each object's position and how upright
# it stands (the z component of its up axis: 1 upright, 0 on its side). Training targets only, never a policy input.
ENVIRONMENT_NAMES = tuple(f"{n}.{k}" for n in OBJECTS for k in ("x", "y", "z", "up"))


def environment_state(truth: PrivilegedTruth) -> np.ndarray:
    """The ``ENVIRONMENT_NAMES`` values of ``truth``, float32."""
    values: list[float] = []
    for name in OBJECTS:
        pose = truth.pose(name)
        _, qx, qy, _ = pose.quaternion
        values += [*pose.position, 1.0 - 2.0 * (qx * qx + qy * qy)]
    return np.asarray(values, dtype=np.float32)


@dataclass
class TwinConfig:
    """Twin options. ``cups_right_only`` is the collection restriction (cups served by the right arm)."""

    image_size: int = 224
    render: bool = True
    cups_right_only: bool = False
    push: bool = True  # whether Fallen's push happens (off only for tests of the layout itself)


class TablewareEnv(ArmCell):
    """The MuJoCo twin of the bimanual ALOHA tableware cell."""

    def __init__(self, config: TwinConfig | None = None) -> None:
        self.config = config or TwinConfig()
        if self.config.image_size <= 0:
            raise ValueError(f"image_size must be positive, got {self.config.image_size}")
        super().__init__(scene.build_model(scene.SceneConfig(image_size=self.config.image_size)),
                         self.config.image_size, scene.PHYSICS_DT)
        self._obj_qpos = {n: self.model.joint(f"{n}/free").qposadr[0] for n in OBJECTS}
        self._obj_body = {n: self.model.body(n).id for n in OBJECTS}
        self.layout: Layout | None = None
        self.scenario = ""
        self.push_started_at: float | None = None  # sim time at which the push began
        self._push_until = -1.0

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

    # ---- the push of "fallen" ------------------------------------------------------------------------------
    def _cup_free(self, cup: str) -> bool:
        """The cup stands on the table, upright, with no gripper near it (it is not being handled)."""
        pose = self.object_pose(cup)
        if pose[2] > 0.01 or task.tilt_of(pose[3:]) > math.radians(10):
            return False
        centre = pose[:3] + np.array([0.0, 0.0, 0.5 * height(cup)])
        return all(np.linalg.norm(self.data.site(f"{arm}_grasp").xpos - centre) > 0.12 for arm in scene.ARMS)

    def _before_substep(self) -> None:  # Fallen's push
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
