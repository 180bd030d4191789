"""The tidy-desk twin as an environment: the same 14-D action, 50 ms control period and three cameras as the
tableware twin (both are ``cell.ArmCell``s), with the bag, bottles and tissue laid out by ``tidy_layouts``.

``desk_state`` is the privileged truth the success checks (``tidy_task``) read: the bag's vertex positions, the
bottles' and tissue's centres and speeds, and where the grippers are.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_agent.twin import scene, tidy_desk, tidy_layouts  # noqa: E402
from robot_agent.twin.cell import ArmCell  # noqa: E402
from robot_agent.twin.tidy_task import DeskState  # noqa: E402
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation  # noqa: E402

SETTLE_S = 1.0  # the bag needs longer than rigid tableware to come to rest (a mouth corner curls up at ~0.8 s)


@dataclass
class TidyEnvConfig:
    """Options of the tidy-desk twin."""

    image_size: int = 224
    render: bool = True
    desk: tidy_desk.TidyDeskConfig = field(default_factory=tidy_desk.TidyDeskConfig)
    solver: tidy_desk.SolverConfig = field(default_factory=tidy_desk.SolverConfig)


def _slide_qpos(model: mujoco.MjModel, bodies: np.ndarray) -> np.ndarray:
    """(n, 3) qpos addresses of the three slide joints of each flex vertex/node body."""
    adr = model.jnt_qposadr[model.body_jntadr[bodies]]
    return adr[:, None] + np.arange(3)[None, :]


def _slide_dof(model: mujoco.MjModel, bodies: np.ndarray) -> np.ndarray:
    """(n, 3) dof addresses of the same joints."""
    adr = model.jnt_dofadr[model.body_jntadr[bodies]]
    return adr[:, None] + np.arange(3)[None, :]


class TidyDeskEnv(ArmCell):
    """The MuJoCo twin of the ALOHA cell with a trash bag, two bottles and a tissue."""

    def __init__(self, config: TidyEnvConfig | None = None) -> None:
        self.config = config or TidyEnvConfig()
        c = self.config
        super().__init__(tidy_desk.build_model(c.desk, c.solver, c.image_size), c.image_size, c.solver.timestep)
        m = self.model
        self.mesh = tidy_desk.bag_mesh(c.desk.bag)
        self.bag_flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, tidy_desk.BAG)
        self.tissue_flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, tidy_desk.TISSUE)
        bag_bodies = m.flex_vertbodyid[m.flex_vertadr[self.bag_flex]:][:m.flex_vertnum[self.bag_flex]]
        self._bag_qpos = _slide_qpos(m, bag_bodies)
        self._bag_dof = _slide_dof(m, bag_bodies)
        self._bag_rest = m.body_pos[bag_bodies].copy()
        nodes = m.flex_nodebodyid[m.flex_nodeadr[self.tissue_flex]:][:m.flex_nodenum[self.tissue_flex]]
        self._tissue_qpos = _slide_qpos(m, nodes)
        self._tissue_dof = _slide_dof(m, nodes)
        self._bottle_qpos = {n: m.joint(f"{n}/free").qposadr[0] for n in tidy_desk.BOTTLES}
        self._bottle_dof = {n: m.joint(f"{n}/free").dofadr[0] for n in tidy_desk.BOTTLES}
        self.layout: tidy_layouts.TidyLayout | None = None

    # ---- episode --------------------------------------------------------------------------------------------
    def reset(self, scenario: str, seed: int) -> RobotObservation:
        """Lay out ``scenario``'s seeded layout with the arms at home and let the bag settle."""
        layout = tidy_layouts.generate(scenario, seed, self.config.desk.bag)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._set_joint_targets(self.spec.home, qpos_too=True)
        verts = tidy_layouts.bag_vertices(layout, self.config.desk.bag, self.mesh)
        d.qpos[self._bag_qpos] = verts - self._bag_rest
        for name, (x, y, yaw) in layout.bottles.items():
            a = self._bottle_qpos[name]
            d.qpos[a:a + 3] = (x, y, 0.0005)
            d.qpos[a + 3:a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        mujoco.mj_kinematics(m, d)
        centre = self._tissue_vertices().mean(axis=0)
        low = self._tissue_vertices()[:, 2].min()
        shift = np.array([layout.tissue[0], layout.tissue[1], 0.001]) - np.array([centre[0], centre[1], low])
        d.qpos[self._tissue_qpos] += shift
        mujoco.mj_forward(m, d)
        for _ in range(int(SETTLE_S / self.config.solver.timestep)):
            mujoco.mj_step(m, d)
        self.layout = layout
        self._t0 = float(d.time)
        self.steps = 0
        return self.observe()

    def bag_vertices(self) -> np.ndarray:
        """(n, 3) world positions of the bag's vertices (``self.mesh`` numbers them)."""
        m = self.model
        a = m.flex_vertadr[self.bag_flex]
        return self.data.flexvert_xpos[a:a + m.flex_vertnum[self.bag_flex]].copy()

    def set_bag_vertices(self, points: np.ndarray) -> None:
        """Put the bag's vertices at ``points`` (n, 3) at rest (to construct a state; not an action)."""
        self.data.qpos[self._bag_qpos] = np.asarray(points) - self._bag_rest
        self.data.qvel[self._bag_dof] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def bottle_pose(self, name: str) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) of a bottle's body frame (its bottom centre)."""
        a = self._bottle_qpos[name]
        return self.data.qpos[a:a + 7].copy()

    def set_bottle_pose(self, name: str, pose: np.ndarray) -> None:
        """Put a bottle at ``pose`` (as ``bottle_pose``) at rest (to construct a state; not an action)."""
        a, v = self._bottle_qpos[name], self._bottle_dof[name]
        self.data.qpos[a:a + 7] = pose
        self.data.qvel[v:v + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _tissue_vertices(self) -> np.ndarray:
        m = self.model
        a = m.flex_vertadr[self.tissue_flex]
        return self.data.flexvert_xpos[a:a + m.flex_vertnum[self.tissue_flex]].copy()

    def desk_state(self) -> DeskState:
        """The privileged truth of the task now."""
        d = self.data
        centres, speeds = {}, {}
        for n in tidy_desk.BOTTLES:
            body = self.model.body(n).id
            centres[n] = d.xipos[body].copy()
            speeds[n] = float(np.linalg.norm(d.qvel[self._bottle_dof[n]:self._bottle_dof[n] + 3]))
        tv = self._tissue_vertices()
        centres[tidy_desk.TISSUE] = tv.mean(axis=0)
        speeds[tidy_desk.TISSUE] = float(np.linalg.norm(d.qvel[self._tissue_dof].mean(axis=0)))
        grippers = {arm: d.site(f"{arm}_grasp").xpos.copy() for arm in scene.ARMS}
        return DeskState(bag=self.bag_vertices(), centres=centres, speeds=speeds, grippers=grippers,
                         tissue_extent=np.ptp(tv, axis=0))

    def truth(self) -> PrivilegedTruth:
        """Object poses for the runtime's privileged block (the bag and tissue by their centroids)."""
        d = self.data
        objects = [ObjectPose(tidy_desk.BAG, tuple(float(v) for v in self.bag_vertices().mean(axis=0)),
                              (1.0, 0.0, 0.0, 0.0))]
        for n in tidy_desk.BOTTLES:
            a = self._bottle_qpos[n]
            objects.append(ObjectPose(n, tuple(float(v) for v in d.qpos[a:a + 3]),
                                      tuple(float(v) for v in d.qpos[a + 3:a + 7])))
        objects.append(ObjectPose(tidy_desk.TISSUE, tuple(float(v) for v in self._tissue_vertices().mean(axis=0)),
                                  (1.0, 0.0, 0.0, 0.0)))
        return PrivilegedTruth(scenario=self.layout.scenario if self.layout else "", objects=tuple(objects),
                               sim_time=self.sim_time)
