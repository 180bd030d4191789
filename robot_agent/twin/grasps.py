"""Where the scripted expert's grasp site closes on an upright cup or bowl, and with what orientation.

A cup is taken whole, top-down, across its body; a bowl by its vertical lip (one finger inside, one outside) at the
side where the gripper's closing axis is radial to the bowl.
"""

from __future__ import annotations

import math

import numpy as np

from robot_agent.twin import hand, rotations
from robot_agent.twin.geometry import base_xy, reach_margin
from robot_agent.twin.tableware import CUPS, SHAPES, Shell

MISS_CUP = 0.075  # missed-grasp shift for a cup (m): beyond the finger pads' half width plus the cup radius
MISS_BOWL = 0.055  # missed-grasp shift for a bowl (m): outward, both fingers outside the lip


def grasp_pose(name: str, pos: np.ndarray, rot: np.ndarray, arm: str, miss: bool = False,
               current: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Grasp site target (world) and orientation for an upright object; ``miss`` puts it beside the object
    (a cup: behind it, clear of the 6 cm wide finger pads; a bowl: outside its lip)."""
    shape = SHAPES[name]
    assert isinstance(shape, Shell)
    b = base_xy(arm)
    if name in CUPS:
        heading = math.atan2(pos[1] - b[1], pos[0] - b[0])
        target = pos + rot @ np.array([0, 0, shape.height - 0.022])
        if miss:
            target = target - MISS_CUP * np.array([math.cos(heading), math.sin(heading), 0.0])
        return target, rotations.top_down(heading + math.pi / 2)
    lip_r = shape.top_radius - shape.wall / 2
    tip_z = shape.height - shape.lip + 0.002
    candidates = []
    for sign in (1.0, -1.0):
        heading = math.atan2(pos[1] - b[1], pos[0] - b[0])
        for _ in range(3):
            u = np.array([math.cos(heading + sign * math.pi / 2), math.sin(heading + sign * math.pi / 2), 0])
            p = pos + lip_r * u
            heading = math.atan2(p[1] - b[1], p[0] - b[0])
        candidates.append((reach_margin(arm, p), p, heading))
    # either side of the bowl well inside the reach: take the one nearer the gripper, so that replanning
    # from a new observation keeps going to the same side
    comfortable = [c for c in candidates if c[0] > 0.04]
    if current is not None and len(comfortable) == 2:
        best = min(comfortable, key=lambda c: float(np.linalg.norm(c[1][:2] - current[:2])))
    else:
        best = max(candidates, key=lambda c: c[0])
    _, p, heading = best
    target = np.array([p[0], p[1], pos[2] + tip_z + hand.FINGERTIP_BELOW_SITE])
    if miss:
        out = np.array([p[0] - pos[0], p[1] - pos[1], 0.0])
        target = target + MISS_BOWL * out / np.linalg.norm(out)
    return target, rotations.top_down(heading + math.pi / 2)
