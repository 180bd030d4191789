"""The scripted motions of "tidy up the desk" — the start of its expert, in the tableware expert's style
(grasp poses from the privileged truth, straight-line moves by differential IK), not yet a planner of subtasks.

Opening the bag: the gripper comes down top-down over the top layer, its closing axis along the bag's length, the
grasp centre ``OPEN_INSET`` inside the top layer's edge and the fingertips ``OPEN_TIP_Z`` above the desk; closing
the fingers bunches the film between the pads (a pinch right at the edge closes on nothing), and lifting the
pinch by ``OPEN_LIFT`` opens the mouth while the bottom layer stays on the desk. Picking a bottle: top-down across
its body below the shoulder, like a cup in the tableware task. Picking the tissue: top-down pinch through it.
"""

from __future__ import annotations

import math

import numpy as np

from robot_agent.twin import rotations
from robot_agent.twin.geometry import base_xy
from robot_agent.twin.hand import FINGERTIP_BELOW_SITE
from robot_agent.twin.reach import Reacher
from robot_agent.twin.tidy_desk import BagMesh, BottleShape

OPEN = 1.0
CLOSED = 0.0
OPEN_INSET = 0.03  # m inside the top layer's edge
OPEN_TIP_Z = 0.002  # m: fingertips just above the desk, pressing on the film
OPEN_LIFT = 0.09  # m
APPROACH_Z = 0.08  # m above the grasp before descending
CLOSE_STEPS = 12
GRASP_BELOW_SHOULDER = 0.02  # m: the bottle is squeezed this far below its shoulder


def _hold(actions: list[np.ndarray], steps: int) -> list[np.ndarray]:
    return [actions[-1]] * steps


def open_bag(reach: Reacher, state: np.ndarray, bag: np.ndarray, mesh: BagMesh, heading: float,
             arm: str = "left") -> list[np.ndarray]:
    """Joint targets that pinch the top layer near the middle of the mouth and lift it (the mouth opens).

    ``bag`` are the bag's vertex positions, ``heading`` the mouth's outward direction (rad).
    """
    outward = np.array([math.cos(heading), math.sin(heading), 0.0])
    edge = bag[mesh.mouth_top[len(mesh.mouth_top) // 2]]
    grasp = edge - OPEN_INSET * outward
    grasp[2] = OPEN_TIP_Z + FINGERTIP_BELOW_SITE
    rot = rotations.top_down(heading)
    acts = reach.move(state, arm, grasp + np.array([0.0, 0.0, APPROACH_Z]), rot, OPEN, speed=0.25)
    acts += reach.move(acts[-1], arm, grasp, rot, OPEN, speed=0.08)
    acts += _hold(acts, 2)
    acts += reach.grip(acts[-1], arm, CLOSED, CLOSE_STEPS)
    acts += reach.move(acts[-1], arm, grasp + np.array([0.0, 0.0, OPEN_LIFT]), rot, CLOSED, speed=0.06)
    return acts


def pick(reach: Reacher, state: np.ndarray, grasp: np.ndarray, arm: str, lift: float = 0.1) -> list[np.ndarray]:
    """Joint targets that take an object top-down at ``grasp`` (the grasp centre, world) and lift it by ``lift``;
    the closing axis is across the arm's reach direction (as the tableware expert takes a cup)."""
    b = base_xy(arm)
    rot = rotations.top_down(math.atan2(grasp[1] - b[1], grasp[0] - b[0]) + math.pi / 2)
    acts = reach.move(state, arm, grasp + np.array([0.0, 0.0, APPROACH_Z]), rot, OPEN, speed=0.25)
    acts += reach.move(acts[-1], arm, grasp, rot, OPEN, speed=0.08)
    acts += reach.grip(acts[-1], arm, CLOSED, CLOSE_STEPS)
    acts += reach.move(acts[-1], arm, grasp + np.array([0.0, 0.0, lift]), rot, CLOSED, speed=0.08)
    return acts


def bottle_grasp(base: np.ndarray, shape: BottleShape) -> np.ndarray:
    """The grasp centre for a standing bottle whose bottom centre is ``base``: on its axis, below the shoulder."""
    return np.asarray(base, dtype=float) + np.array([0.0, 0.0, shape.body_height - GRASP_BELOW_SHOULDER])
