"""The scripted expert: turns a subtask into the next H joint targets by differential IK (mink).

``ExpertPlanner.plan_chunk`` is stateless: it reads the phase of the subtask off the observation alone (proprio
state + privileged object poses) — approaching, grasping, carrying, placing, releasing, withdrawing — and plans
from there, so it can be called at any chunk boundary, after a preemption, a fault or a push. The scripted
Cerebellum and the episode runner both call it chunk after chunk with fresh observations.

Grasps: a cup is taken whole, top-down, across its body; a bowl by its vertical lip (one finger inside, one
outside) at the side where the gripper's closing axis is radial to the bowl; a fallen cup across its body from
above, then lifted and turned about the closing axis until it stands, set down and released. Turning leaves the
hand's wide housing hanging low behind the cup, so before the turn the lying cup is yawed and carried a few cm
until that footprint (``hand``) clears the other tableware. The arm is the one
named by an arm-explicit subtask, else chosen by reachability (``task.subtask_arm``). Within a chunk no joint
moves faster than the robot's top speed, which the agent's safety filter enforces: the robot executes what the
recorded demonstrations show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from robot_agent.twin import grasps, hand, kinematics, rotations, scene, task
from robot_agent.twin.geometry import base_xy
from robot_agent.twin.tableware import CUP, CUPS, PLATE, SHAPES, Shell
from trisystem.observation import PrivilegedTruth
from trisystem.vocabulary import Subtask, Vocabulary

OPEN = 1.0
CLOSED = 0.0
HELD_MAX_OPENING = 0.9  # a gripper opened less than this, with the object between the fingers, holds it
CARRY_CLEARANCE = 0.13  # carried object's bottom at least this high (m) above the table
IDLE_SAFE_Z = 0.2  # an idle arm rises to this height (m) before heading home
IDLE_RISE = 0.012  # m per control step
RIGHTING_DROP = 0.01  # m: a righted cup is released this high above the table
BACK_OFF = 0.08  # m: an opened gripper backs off this far along its approach axis before it rises
PARK = {"left": (-0.4, 0.2, 0.2), "right": (0.4, 0.2, 0.2)}  # where an idle arm holds an object (grasp centre, m)
# A measured state may overshoot a joint limit this much (rad; gripper opening) and still be planned: a push in a
# Fallen recording drove the right wrist 0.19 rad past its limit. Far beyond it is no state of this robot.
LIMIT_SLACK = 0.5


@dataclass(frozen=True)
class ExpertConfig:
    """Speeds and timings of the scripted motions."""

    speed: float = 0.22  # m/s for free moves
    slow_speed: float = 0.08  # m/s near objects (descend, place)
    turn_speed: float = 1.2  # rad/s of gripper reorientation (slower turns give a held cup more time to creep)
    close_steps: int = 8  # control steps to close the gripper
    settle_steps: int = 4
    open_steps: int = 8  # smoothstep peaks at 1.5 / steps a step: 8 keeps it under the gripper's top speed
    home_speed: float = 1.2  # rad/s joint-space return to home
    ik_iterations: int = 2


@dataclass(frozen=True)
class Waypoint:
    """A Cartesian target for the active arm's grasp site, the gripper command, and the move's length."""

    position: np.ndarray
    rotation: np.ndarray
    gripper: float
    steps: int
    phase: str


@dataclass(frozen=True)
class Plan:
    """A chunk of joint targets (H, 14) with the phase label of each step."""

    actions: np.ndarray
    phases: tuple[str, ...]
    arm: str


def _obj(truth: PrivilegedTruth, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation matrix) of an object's body frame."""
    p = truth.pose(name)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(p.quaternion, dtype=float))
    return np.asarray(p.position, dtype=float), r.reshape(3, 3)


class ExpertPlanner:
    """Plans joint-target chunks for a subtask from an observation (stateless between calls)."""

    def __init__(self, config: ExpertConfig | None = None, vocab: Vocabulary | None = None) -> None:
        from trisystem import vocabulary

        self.config = config or ExpertConfig()
        self.vocab = vocab or vocabulary.load()
        self.model = kinematics.arms_model()
        self.idx = scene.Indices.of(self.model)
        self.data = mujoco.MjData(self.model)
        self.configuration = mink.Configuration(self.model)
        self.frame_tasks = {arm: mink.FrameTask(f"{arm}_grasp", "site", position_cost=1.0, orientation_cost=0.3,
                                                lm_damping=1e-3) for arm in scene.ARMS}
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        # each control step integrates ik_iterations solutions: together they stay within the robot's top joint
        # speed, so the IK turns the wrist the way the robot can instead of flipping it through a singularity
        top = {f"vx300s_{arm}/{j}": float(scene.MAX_SPEED[7 * k + i]) / self.config.ik_iterations
               for k, arm in enumerate(scene.ARMS) for i, j in enumerate(scene.ARM_JOINTS)}
        self.limits = [mink.ConfigurationLimit(self.model), mink.VelocityLimit(self.model, top)]
        self.dt = 1.0 / scene.CONTROL_HZ
        self.home = scene.HOME.copy()
        self._lower, self._upper = scene.arm_limits(self.model)

    # ---- public API ----------------------------------------------------------------------------------------
    def plan_chunk(self, state: np.ndarray, truth: PrivilegedTruth, subtask: str, horizon: int = 50,
                   miss_grasp: bool = False) -> np.ndarray:
        """The next ``horizon`` joint targets (H, 14) float32 for ``subtask`` from this observation.

        ``miss_grasp`` moves the grasp point beside the object (the missed-grasp fault). ``ValueError`` for a
        bad state or horizon, ``KeyError`` for a subtask outside the vocabulary.
        """
        return self.plan(state, truth, subtask, horizon, miss_grasp).actions

    def plan(self, state: np.ndarray, truth: PrivilegedTruth, subtask: str, horizon: int = 50,
             miss_grasp: bool = False) -> Plan:
        """Like ``plan_chunk`` but also returns each step's phase label and the arm used."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (14,) or not np.isfinite(state).all():
            raise ValueError(f"state must be a finite (14,) vector, got shape {state.shape}")
        outside = np.flatnonzero((state < self._lower - LIMIT_SLACK) | (state > self._upper + LIMIT_SLACK))
        if outside.size:
            names = [scene.joint_names()[i] for i in outside]
            raise ValueError(f"state outside the twin's joint limits at {names}: {state[outside].tolist()}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        horizon = int(horizon)
        # a pose a push drove past a limit (within the slack) is planned from the nearest inside: the IK, held to
        # the robot's speed, could not bring it back in one step
        state = np.clip(state, self._lower, self._upper)
        moves_cups = subtask != self.vocab.terminal and self.vocab.base_of(subtask).object == "cup"
        letting_go = self._holding_placed(state, truth, righted=not moves_cups)
        if subtask == self.vocab.terminal:
            return self._go_home(state, None, horizon, "done", letting_go)
        sub = self.vocab.get(subtask)
        base = self.vocab.base_of(subtask)
        arm = task.subtask_arm(sub, truth, state)
        frames = kinematics.grasp_frames(state)
        if base.recovery:
            wps = self._right_cup(truth, frames[arm], arm)
        else:
            wps = self._pick_place(sub, base, truth, frames[arm], arm, miss_grasp)
        if wps is None:
            return self._go_home(state, arm, horizon, "withdraw", letting_go)
        return self._execute(state, arm, wps, horizon, letting_go)

    # ---- pick and place ------------------------------------------------------------------------------------
    def _roles(self, sub: Subtask, base: Subtask, truth: PrivilegedTruth, arm: str) -> tuple[str, str]:
        if base.object == "cup":
            lifted = [c for c in CUPS if _obj(truth, c)[0][2] > 0.02 and not task.cup_in_cup(truth)]
            if lifted:
                other = CUPS[1 - CUPS.index(lifted[0])]
                return lifted[0], other
            return task.cup_roles(truth, arm=arm, side=sub.side)
        return base.object, "plate" if base.object == "large_bowl" else "large_bowl"

    def grasp_site(self, truth: PrivilegedTruth, name: str, arm: str, current: np.ndarray | None = None
                   ) -> np.ndarray:
        """Where ``arm``'s grasp site closes on upright object ``name`` (of a bowl, the side nearer ``current``)."""
        pos, rot = _obj(truth, name)
        return grasps.grasp_pose(name, pos, rot, arm, current=current)[0]

    def _held(self, name: str, truth: PrivilegedTruth, g: kinematics.GraspFrame) -> bool:
        """The object is between the fingers of a (partly) closed gripper."""
        if g.gripper > HELD_MAX_OPENING:
            return False
        return self._between_fingers(name, truth, g)

    def _between_fingers(self, name: str, truth: PrivilegedTruth, g: kinematics.GraspFrame,
                         slack: float = 0.0) -> bool:
        """The grasp centre sits where a grasp of ``name`` holds it (``slack`` widens the zone along the axis)."""
        pos, rot = _obj(truth, name)
        local = rot.T @ (g.position - pos)
        shape = SHAPES[name]
        assert isinstance(shape, Shell)
        radial = math.hypot(local[0], local[1])
        if name in CUPS:
            return radial < 0.018 + 0.3 * slack and 0.015 - slack < local[2] < shape.height + 0.01
        lip_r = shape.top_radius - shape.wall / 2
        return abs(radial - lip_r) < 0.014 and shape.height - 0.02 < local[2] < shape.height + 0.035

    def _place_height(self, name: str, target: str, truth: PrivilegedTruth) -> float:
        """World z for the carried object's bottom at release."""
        tz = _obj(truth, target)[0][2]
        if target == "plate":
            return tz + PLATE.thickness + 0.006
        if target == "large_bowl":
            return tz + task.NEST_SMALL + 0.025  # released above the large bowl's rim: the fingers must not touch it
        return tz + task.NEST_CUP + 0.012

    def _pick_place(self, sub: Subtask, base: Subtask, truth: PrivilegedTruth, g: kinematics.GraspFrame, arm: str,
                    miss: bool) -> list[Waypoint] | None:
        cfg = self.config
        name, target = self._roles(sub, base, truth, arm)
        pos, rot = _obj(truth, name)
        done = task.subtask_succeeded(base.text, truth, self.vocab)
        wps: list[Waypoint] = []
        if done:
            if self._between_fingers(name, truth, g) or np.linalg.norm(g.position - pos) < 0.12:
                wps += self._release_and_lift(g)
                return wps
            return None
        held = self._held(name, truth, g)
        if not held:
            gp, gr = grasps.grasp_pose(name, pos, rot, arm, miss, current=g.position)
            wps += self._approach(g, gp, gr)
            wps.append(Waypoint(gp, gr, CLOSED, cfg.close_steps, "grasp"))
            wps.append(Waypoint(gp, gr, CLOSED, cfg.settle_steps, "grasp"))
            ee_to_bottom = gp[2] - pos[2]
            cur_pos, cur_rot, obj_xy_offset = gp, gr, pos[:2] - gp[:2]
        else:
            ee_to_bottom = g.position[2] - pos[2]
            cur_pos, cur_rot, obj_xy_offset = g.position, g.rotation, pos[:2] - g.position[:2]
            wps.append(Waypoint(cur_pos, cur_rot, CLOSED, 2, "grasp"))
        tpos = _obj(truth, target)[0]
        carry_z = CARRY_CLEARANCE + ee_to_bottom
        above = np.array([tpos[0] - obj_xy_offset[0], tpos[1] - obj_xy_offset[1], carry_z])
        place_z = self._place_height(name, target, truth) + ee_to_bottom
        xy_err = np.linalg.norm(cur_pos[:2] - above[:2])
        if xy_err > 0.01 or cur_pos[2] > place_z + 0.02:
            if xy_err > 0.01 and cur_pos[2] < carry_z - 0.01:
                lift = np.array([cur_pos[0], cur_pos[1], carry_z])
                wps.append(self._move(cur_pos, cur_rot, lift, cur_rot, CLOSED, "lift", slow=True))
                cur_pos = lift
            if xy_err > 0.01:
                wps.append(self._move(cur_pos, cur_rot, above, cur_rot, CLOSED, "carry"))
                cur_pos = above
            place = np.array([above[0], above[1], place_z])
            wps.append(self._move(cur_pos, cur_rot, place, cur_rot, CLOSED, "place", slow=True))
            wps.append(Waypoint(place, cur_rot, CLOSED, 2, "place"))
            cur_pos = place
        wps.append(Waypoint(cur_pos, cur_rot, OPEN, cfg.open_steps, "release"))
        up = cur_pos + np.array([0, 0, 0.08])
        wps.append(self._move(cur_pos, cur_rot, up, cur_rot, OPEN, "withdraw", slow=True))
        return wps

    def _release_and_lift(self, g: kinematics.GraspFrame | Waypoint) -> list[Waypoint]:
        """Open, back off along the approach axis (clear of the object), then rise."""
        back = g.position - BACK_OFF * g.rotation[:, 0]
        up = back + np.array([0.0, 0.0, 0.06])
        return [Waypoint(g.position, g.rotation, OPEN, self.config.open_steps, "release"),
                self._move(g.position, g.rotation, back, g.rotation, OPEN, "withdraw", slow=True),
                self._move(back, g.rotation, up, g.rotation, OPEN, "withdraw", slow=True)]

    def _approach(self, g: kinematics.GraspFrame, gp: np.ndarray, gr: np.ndarray) -> list[Waypoint]:
        """Open, rise if low and far, go above the grasp point, descend onto it."""
        wps = []
        pre = gp + np.array([0, 0, 0.09])
        cur, cur_r = g.position, g.rotation
        near_column = np.linalg.norm(cur[:2] - gp[:2]) < 0.012 and gp[2] - 0.005 <= cur[2] <= pre[2] + 0.01
        if near_column and rotations.angle_between(cur_r, gr) < 0.15:
            wps.append(self._move(cur, cur_r, gp, gr, OPEN, "approach", slow=True))
            return wps
        if g.gripper < 0.95:
            wps.append(Waypoint(cur, cur_r, OPEN, self.config.open_steps, "approach"))
        if cur[2] < pre[2] - 0.02 and np.linalg.norm(cur[:2] - gp[:2]) > 0.03:
            up = np.array([cur[0], cur[1], pre[2]])
            wps.append(self._move(cur, cur_r, up, cur_r, OPEN, "approach", slow=True))
            cur = up
        wps.append(self._move(cur, cur_r, pre, gr, OPEN, "approach"))
        wps.append(self._move(pre, gr, gp, gr, OPEN, "approach", slow=True))
        return wps

    # ---- righting the fallen cup ---------------------------------------------------------------------------
    def _right_cup(self, truth: PrivilegedTruth, g: kinematics.GraspFrame, arm: str) -> list[Waypoint] | None:
        cfg = self.config
        tilted = [c for c in CUPS if task.tilt_of(truth.pose(c).quaternion) > task.UPRIGHT_TILT]
        if not tilted:
            # a cup that slid in the fingers while turning may be held near its bottom edge
            held = [c for c in CUPS if self._between_fingers(c, truth, g, slack=0.025)]
            if not held:
                return None
            bottom = _obj(truth, held[0])[0][2]
            if g.gripper <= HELD_MAX_OPENING and bottom > RIGHTING_DROP + 0.005:
                # righted but still in the air (the chunk ended mid-way): set it down before letting go
                return self._set_down(truth, held[0], arm, g.position, g.rotation, g.position[2] - bottom)
            return self._release_and_lift(g)
        cup = tilted[0]
        pos, rot = _obj(truth, cup)
        up = rot[:, 2]
        held = self._held(cup, truth, g)
        wps: list[Waypoint] = []
        if not held:
            along = 0.045
            centre = pos + along * up
            axis_h = np.array([up[0], up[1], 0.0])
            axis_h /= np.linalg.norm(axis_h) + 1e-9
            yaw = math.atan2(axis_h[1], axis_h[0]) + math.pi / 2  # closing axis across the cup
            # pick the yaw (of the two opposite ones) closer to the arm's natural one
            b = base_xy(arm)
            heading = math.atan2(centre[1] - b[1], centre[0] - b[0]) + math.pi / 2
            if math.cos(yaw - heading) < 0:
                yaw += math.pi
            gr = rotations.top_down(yaw)
            gz = max(centre[2], 0.0) + 0.008
            gp = np.array([centre[0], centre[1], max(gz, 0.006 + hand.FINGERTIP_BELOW_SITE)])
            wps += self._approach(g, gp, gr)
            wps.append(Waypoint(gp, gr, CLOSED, cfg.close_steps, "grasp"))
            wps.append(Waypoint(gp, gr, CLOSED, cfg.settle_steps, "grasp"))
            cur, cur_r = gp, gr
            site_along = along
        else:
            cur, cur_r = g.position, g.rotation
            site_along = float(np.dot(g.position - pos, up))
        # turned upright about the closing axis, the approach axis lies horizontal
        turn = rotations.rot_between(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
        return wps + self._set_down(truth, cup, arm, cur, turn @ cur_r, site_along, cur_r)

    def _set_down(self, truth: PrivilegedTruth, cup: str, arm: str, cur: np.ndarray, upright_r: np.ndarray,
                  site_along: float, cur_r: np.ndarray | None = None) -> list[Waypoint]:
        """Stand the held cup on the table and let go. A cup still lying in the hand (``cur_r``) is first yawed
        about the vertical, the hand still pointing down, then turned upright about the closing axis into
        ``upright_r`` so yawed; it is carried, lowered and released. Turning leaves the approach axis horizontal
        along the cup's former top, so the yaw both keeps it near the arm's radial heading (the wrist reaches it)
        and, with the carry, keeps the lowered hand and its back-off clear of the other tableware (``hand``). Both
        are the cheapest that do, on a grid fixed to the table (where none does, those that keep the most room), and
        happen high enough that the lying cup passes over everything."""
        approach = upright_r[:, 0]
        around = hand.obstacles(truth, cup)
        dyaw, xy = hand.set_down_pose(around, cur[:2], math.atan2(approach[1], approach[0]), arm,
                                      bottom=site_along + RIGHTING_DROP - hand.HALF_HEIGHT,
                                      back_off=BACK_OFF, may_yaw=cur_r is not None)
        yawed = rotations.axis_angle(np.array([0.0, 0.0, 1.0]), dyaw)
        final_r = yawed @ upright_r
        shifted = float(np.linalg.norm(xy - cur[:2])) > 1e-6
        moved = dyaw != 0.0 or shifted
        # turned high enough that the cup clears the table; yawed and carried, still lying, high enough that it
        # clears the tops of the others
        turn_z = max(cur[2], site_along + 0.05)
        carry_z = max([turn_z] + [ob.top + CUP.top_radius + 0.01 for ob in around]) if moved else turn_z
        wps: list[Waypoint] = []
        r = upright_r if cur_r is None else cur_r
        if cur[2] < carry_z - 0.005:
            lifted = np.array([cur[0], cur[1], carry_z])
            wps.append(self._move(cur, r, lifted, r, CLOSED, "lift", slow=True))
            cur = lifted
        if dyaw != 0.0:
            wps.append(self._move(cur, r, cur, yawed @ r, CLOSED, "turn"))
            r = yawed @ r
        if shifted:
            over = np.array([xy[0], xy[1], cur[2]])
            wps.append(self._move(cur, r, over, r, CLOSED, "carry", slow=True))
            cur = over
        if cur[2] > turn_z + 0.005:
            low = np.array([cur[0], cur[1], turn_z])
            wps.append(self._move(cur, r, low, r, CLOSED, "carry", slow=True))
            cur = low
        # the turn swings the hand down behind the cup, into the footprint kept clear
        if rotations.angle_between(r, final_r) > 1e-3:
            wps.append(self._move(cur, r, cur, final_r, CLOSED, "turn"))
        # let go just above the table: an upright cup lands standing
        down = np.array([cur[0], cur[1], site_along + RIGHTING_DROP])
        wps.append(self._move(cur, final_r, down, final_r, CLOSED, "place", slow=True))
        wps += self._release_and_lift(Waypoint(down, final_r, CLOSED, 1, "place"))
        return wps

    # ---- trajectory generation -----------------------------------------------------------------------------
    def _move(self, p0: np.ndarray, r0: np.ndarray, p1: np.ndarray, r1: np.ndarray, grip: float, phase: str,
              slow: bool = False) -> Waypoint:
        cfg = self.config
        dist = float(np.linalg.norm(p1 - p0))
        ang = rotations.angle_between(r0, r1)
        t = max(dist / (cfg.slow_speed if slow else cfg.speed), ang / cfg.turn_speed, 0.15)
        return Waypoint(np.asarray(p1, dtype=float), np.asarray(r1, dtype=float), grip,
                        max(1, int(math.ceil(t * scene.CONTROL_HZ))), phase)

    def _ik_step(self, arm: str, q: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        cfg = self.configuration
        cfg.update(q)
        ft = self.frame_tasks[arm]
        ft.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(rotations.quat(rot)), pos))
        self.posture.set_target(q)
        keep = np.ones(self.model.nv, dtype=bool)
        keep[self.idx.arm_dof[arm]] = False
        for _ in range(self.config.ik_iterations):
            v = mink.solve_ik(cfg, [ft, self.posture], self.dt, "daqp", damping=1e-3, limits=self.limits)
            v[keep] = 0.0
            cfg.integrate_inplace(v, self.dt)
        return cfg.q.copy()

    def _qpos_from_state(self, state: np.ndarray) -> np.ndarray:
        q = np.zeros(self.model.nq)
        kinematics.set_state(self.model, self.data, self.idx, state)
        q[:] = self.data.qpos
        return q

    def _action(self, q: np.ndarray, grips: dict[str, float]) -> np.ndarray:
        a = np.empty(14)
        for k, arm in enumerate(scene.ARMS):
            a[7 * k:7 * k + 6] = q[self.idx.arm_qpos[arm]]
            a[7 * k + 6] = grips[arm]
        return a

    def _arm_frame(self, q: np.ndarray, arm: str) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        s = self.data.site(f"{arm}_grasp")
        return s.xpos.copy(), s.xmat.reshape(3, 3).copy()

    def _idle_arm_step(self, q: np.ndarray, arm: str, holding: bool) -> np.ndarray:
        """One step of an arm not in use. An arm holding something (its subtask was interrupted) carries it to a
        parking spot on its own side, out of the other arm's way, and holds it there; an empty arm rises straight
        up to a safe height (so it sweeps over, not through, the tableware) and then returns home in joint space."""
        if holding:
            pos, rot = self._arm_frame(q, arm)
            goal = np.array([PARK[arm][0], PARK[arm][1], max(pos[2], PARK[arm][2])])
            delta = goal - pos
            dist = float(np.linalg.norm(delta))
            if dist < 0.003:
                return q
            return self._ik_step(arm, q, pos + delta * min(1.0, IDLE_RISE / dist), rot)
        k = scene.ARMS.index(arm)
        adr = self.idx.arm_qpos[arm]
        err = self.home[7 * k:7 * k + 6] - q[adr]
        if np.abs(err).max() > 0.05:
            pos, rot = self._arm_frame(q, arm)
            if pos[2] < IDLE_SAFE_Z - 0.005:
                target = pos + np.array([0.0, 0.0, min(IDLE_RISE, IDLE_SAFE_Z - pos[2])])
                return self._ik_step(arm, q, target, rot)
        q = q.copy()
        q[adr] += np.clip(err, -self.config.home_speed * self.dt, self.config.home_speed * self.dt)
        return q

    def _holding(self, state: np.ndarray, letting_go: frozenset[str] = frozenset()) -> dict[str, bool]:
        """Arms whose gripper is closed on something (neither open nor shut on nothing) they still carry."""
        return {a: 0.05 < float(state[7 * k + 6]) < HELD_MAX_OPENING and a not in letting_go
                for k, a in enumerate(scene.ARMS)}

    def _holding_placed(self, state: np.ndarray, truth: PrivilegedTruth, righted: bool) -> frozenset[str]:
        """Arms still closed on an object whose goal already holds, and with ``righted`` (a subtask that moves no
        cup) on a cup standing on the table. A Critic may call a subtask done the moment the object rests in
        place, before the release; carrying it on to the parking spot would undo the goal, so such an arm opens
        where it is (and keeps still while it opens) instead."""
        placed = [n for obj, ok in task.goal_checks(truth).items() if ok for n in task.goal_objects(obj)]
        if righted:
            placed += [c for c in CUPS if _obj(truth, c)[0][2] < 2 * RIGHTING_DROP
                       and task.tilt_of(truth.pose(c).quaternion) <= task.UPRIGHT_TILT]
        return frozenset(a for n in placed if (a := task.holding_arm(truth, state, [n])) is not None)

    def _execute(self, state: np.ndarray, arm: str, wps: list[Waypoint], horizon: int,
                 letting_go: frozenset[str] = frozenset()) -> Plan:
        q = self._qpos_from_state(state)
        other = scene.ARMS[1 - scene.ARMS.index(arm)]
        holding = self._holding(state, letting_go)
        still = dict.fromkeys(letting_go, self.config.open_steps)
        grips = {a: float(state[7 * k + 6]) for k, a in enumerate(scene.ARMS)}
        grips[other] = CLOSED if holding[other] else OPEN
        frames = kinematics.grasp_frames(state)
        pos, rot = frames[arm].position, frames[arm].rotation
        actions, phases = [], []
        g_prev = grips[arm]
        if wps and wps[0].gripper == CLOSED and g_prev < HELD_MAX_OPENING:
            g_prev = CLOSED  # keep squeezing what is held: easing off even briefly lets a bowl lip slip
        for wp in wps:
            r0, r1 = rotations.quat(rot), rotations.quat(wp.rotation)
            for i in range(wp.steps):
                s = (i + 1) / wp.steps
                s = s * s * (3 - 2 * s)  # smoothstep: no jerk at waypoints
                p = pos + s * (wp.position - pos)
                rq = rotations.slerp(r0, r1, s)
                q = self._ik_step(arm, q, p, rq)
                if len(actions) >= still.get(other, 0):
                    q = self._idle_arm_step(q, other, holding[other])
                grips[arm] = g_prev + s * (wp.gripper - g_prev)
                actions.append(self._action(q, grips))
                phases.append(wp.phase)
                if len(actions) >= horizon:
                    return Plan(np.asarray(actions, dtype=np.float32), tuple(phases), arm)
            pos, rot, g_prev = wp.position, wp.rotation, wp.gripper
        # the script is done: withdraw to home for the rest of the chunk
        holding[arm] = False
        rest = self._go_home_from(q, grips, holding, horizon - len(actions), still, start=len(actions))
        actions += rest
        phases += ["withdraw"] * len(rest)
        return Plan(np.asarray(actions, dtype=np.float32), tuple(phases), arm)

    def _go_home_from(self, q: np.ndarray, grips: dict[str, float], holding: dict[str, bool],
                      n: int, still: dict[str, int], start: int = 0) -> list[np.ndarray]:
        """``n`` steps of both arms going home, the chunk's steps ``start`` on; an arm in ``still`` keeps still
        until that step of the chunk (it is opening)."""
        out = []
        grips = {a: CLOSED if holding[a] else OPEN for a in grips}
        for i in range(start, start + n):
            for a in scene.ARMS:
                if i >= still.get(a, 0):
                    q = self._idle_arm_step(q, a, holding[a])
            out.append(self._action(q, grips))
        return out

    def _go_home(self, state: np.ndarray, arm: str | None, horizon: int, phase: str,
                 letting_go: frozenset[str] = frozenset()) -> Plan:
        q = self._qpos_from_state(state)
        grips = {a: float(state[7 * k + 6]) for k, a in enumerate(scene.ARMS)}
        holding = self._holding(state, letting_go)
        if arm is not None:
            holding[arm] = False  # the subtask is done with this arm: let go
        acts = self._go_home_from(q, grips, holding, horizon, dict.fromkeys(letting_go, self.config.open_steps))
        return Plan(np.asarray(acts, dtype=np.float32), (phase,) * horizon, arm or "")
