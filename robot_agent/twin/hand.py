"""The gripper's footprint when its approach axis lies horizontal, and how far it keeps from the other tableware.

Righting a fallen cup turns the gripper about its closing axis until the approach axis is horizontal. The housing
behind the fingers, 15 cm wide along the closing axis, then hangs at the cup's height behind the cup, and backing
off after the release sweeps it further back: where the expert lets that happen decides whether it tips the other
cup (robot_agent/twin/README.md). The extents below were measured on the twin's vx300s gripper in the grasp site's
frame (x approach, y closing axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_agent.twin import task
from robot_agent.twin.geometry import up_axis
from robot_agent.twin.tableware import OBJECTS, SHAPES, Plate
from trisystem.observation import PrivilegedTruth

FRONT = 0.03  # the fingertips' reach past the grasp site (m)
BACK = 0.153  # the housing's rear edge behind the grasp site
HALF_WIDTH = 0.075  # the housing's half width along the closing axis
HALF_HEIGHT = 0.046  # the hand's half extent along its third axis, vertical when the approach is horizontal
RESTING_Z = 0.05  # an object's frame below this height (m) rests on the table or in another one


@dataclass(frozen=True)
class Obstacle:
    """An object as the hand sees it from above: a disc of ``radius`` at ``xy``, ``top`` metres high."""

    name: str
    xy: np.ndarray
    radius: float
    top: float


def obstacles(truth: PrivilegedTruth, skip: str) -> list[Obstacle]:
    """Every object but ``skip`` that rests on the table (or on another) as a disc: an upright one by its widest
    radius, a fallen one by the disc around its length. One in the air is in a hand, and moves on."""
    out = []
    for name in OBJECTS:
        if name == skip:
            continue
        pose = truth.pose(name)
        pos = np.asarray(pose.position, dtype=float)
        if pos[2] > RESTING_Z:
            continue
        shape = SHAPES[name]
        if isinstance(shape, Plate):
            out.append(Obstacle(name, pos[:2], shape.radius, pos[2] + shape.thickness))
            continue
        if task.tilt_of(pose.quaternion) > task.FALLEN_TILT:
            centre = pos + 0.5 * shape.height * up_axis(np.asarray(pose.quaternion, dtype=float))
            out.append(Obstacle(name, centre[:2], 0.5 * shape.height, centre[2] + shape.top_radius))
        else:
            out.append(Obstacle(name, pos[:2], shape.top_radius, pos[2] + shape.height))
    return out


def clearance(site_xy: np.ndarray, approach_yaw: float, back_off: float, bottom: float,
              around: list[Obstacle]) -> float:
    """Smallest horizontal gap (m; negative: overlap) between the footprint of a hand whose grasp site is at
    ``site_xy``, approach axis horizontal at heading ``approach_yaw``, swept back by ``back_off`` along it, and each
    obstacle whose top rises above the hand's ``bottom`` (m). ``inf`` when none does."""
    a = np.array([math.cos(approach_yaw), math.sin(approach_yaw)])
    c = np.array([-a[1], a[0]])
    gap = math.inf
    for ob in around:
        if ob.top <= bottom:
            continue
        d = ob.xy - np.asarray(site_xy, dtype=float)[:2]
        along, across = float(d @ a), float(d @ c)
        da = max(-(BACK + back_off) - along, along - FRONT, 0.0)
        dc = max(abs(across) - HALF_WIDTH, 0.0)
        gap = min(gap, math.hypot(da, dc) - ob.radius)
    return gap

