"""Cartesian moves of one arm's grasp centre by differential IK (mink), as 14-D joint targets: the building block
of scripted motions on the twin (the tidy-desk tests' opening and placing motions, its expert to come)."""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from robot_agent.twin import kinematics, rotations, scene

TURN_SPEED = 1.2  # rad/s, as the tableware expert turns a held cup (a turn in one step throws what the hand holds)


class Reacher:
    """Straight-line moves of an arm's grasp centre at a bounded speed, the other arm held where it is."""

    def __init__(self, ik_iterations: int = 2) -> None:
        self.model = kinematics.arms_model()
        self.idx = scene.Indices.of(self.model)
        self.data = mujoco.MjData(self.model)
        self.configuration = mink.Configuration(self.model)
        self.tasks = {arm: mink.FrameTask(f"{arm}_grasp", "site", position_cost=1.0, orientation_cost=0.3,
                                          lm_damping=1e-3) for arm in scene.ARMS}
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.dt = 1.0 / scene.CONTROL_HZ
        self.ik_iterations = ik_iterations

    def _ik(self, arm: str, q: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        cfg = self.configuration
        cfg.update(q)
        self.tasks[arm].set_target(mink.SE3.from_rotation_and_translation(mink.SO3(rotations.quat(rot)), pos))
        self.posture.set_target(q)
        frozen = np.ones(self.model.nv, dtype=bool)
        frozen[self.idx.arm_dof[arm]] = False
        for _ in range(self.ik_iterations):
            v = mink.solve_ik(cfg, [self.tasks[arm], self.posture], self.dt, "daqp", damping=1e-3,
                              limits=self.limits)
            v[frozen] = 0.0
            cfg.integrate_inplace(v, self.dt)
        return cfg.q.copy()

    def move(self, state: np.ndarray, arm: str, pos: np.ndarray, rot: np.ndarray, gripper: float,
             speed: float = 0.1, turn_speed: float = TURN_SPEED) -> list[np.ndarray]:
        """Joint targets (14,) taking ``arm``'s grasp centre from where ``state`` has it to ``pos`` / ``rot`` in a
        straight line at ``speed`` (m/s) and turning at ``turn_speed`` (rad/s) at most, its gripper ramped to
        ``gripper``; at least one target."""
        state = np.asarray(state, dtype=np.float64)
        kinematics.set_state(self.model, self.data, self.idx, state)
        q = self.data.qpos.copy()
        start = kinematics.grasp_frames(state)[arm]
        k = scene.ARMS.index(arm)
        g0 = float(state[7 * k + 6])
        turn = rotations.angle_between(start.rotation, np.asarray(rot))
        n = max(1, int(np.ceil(max(np.linalg.norm(np.asarray(pos) - start.position) / speed, turn / turn_speed)
                               / self.dt)))
        r0, r1 = rotations.quat(start.rotation), rotations.quat(rot)
        out = []
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3 - 2 * s)  # smoothstep: no jerk at the ends
            q = self._ik(arm, q, start.position + s * (np.asarray(pos) - start.position), rotations.slerp(r0, r1, s))
            a = state.copy()
            a[7 * k:7 * k + 6] = q[self.idx.arm_qpos[arm]]
            a[7 * k + 6] = g0 + s * (gripper - g0)
            out.append(a)
        return out

    @staticmethod
    def grip(state: np.ndarray, arm: str, gripper: float, steps: int) -> list[np.ndarray]:
        """``steps`` joint targets that hold ``arm`` where ``state`` has it and ramp its gripper to ``gripper``."""
        state = np.asarray(state, dtype=np.float64)
        k = scene.ARMS.index(arm)
        g0 = float(state[7 * k + 6])
        out = []
        for i in range(1, steps + 1):
            a = state.copy()
            a[7 * k + 6] = g0 + i / steps * (gripper - g0)
            out.append(a)
        return out
