"""The gripper's footprint when its approach axis lies horizontal, its clearance from the other tableware, and
where a righted cup is set down so that the footprint keeps clear.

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
from robot_agent.twin.geometry import base_xy, reach_margin, up_axis
from robot_agent.twin.tableware import OBJECTS, footprint_radius, height
from trisystem.observation import PrivilegedTruth

FINGERTIP_BELOW_SITE = 0.024  # m: the fingertips reach this far past the grasp site along the approach axis
FRONT = 0.03  # the fingertips' reach past the grasp site, with the pads' rounding (m)
BACK = 0.153  # the housing's rear edge behind the grasp site
HALF_WIDTH = 0.075  # the housing's half width along the closing axis
HALF_HEIGHT = 0.046  # the hand's half extent along its third axis, vertical when the approach is horizontal
RESTING_Z = 0.05  # an object's frame below this height (m) rests on the table or in another one
# Where a righted cup may be set down: within SET_DOWN_REACH (m) of where it lay, on a SET_DOWN_STEP grid, with the
# hand yawed about the vertical; the hand and its back-off keep SET_DOWN_GAP (m) from the other tableware.
SET_DOWN_STEP = 0.03
SET_DOWN_REACH = 0.065
SET_DOWN_GAP = 0.01
# A righted cup leaves the hand's approach axis horizontal: one further than OFF_RADIAL (rad) from the arm's radial
# heading strains the wrist, and a yaw never ends further than MAX_OFF_RADIAL (the IK fell short and stalled there)
OFF_RADIAL = math.radians(30)
MAX_OFF_RADIAL = math.radians(75)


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
    fallen = set(task.fallen_objects(truth))
    out = []
    for name in OBJECTS:
        pose = truth.pose(name)
        pos = np.asarray(pose.position, dtype=float)
        if name == skip or pos[2] > RESTING_Z:
            continue
        if name in fallen:
            centre = pos + 0.5 * height(name) * up_axis(np.asarray(pose.quaternion, dtype=float))
            out.append(Obstacle(name, centre[:2], 0.5 * height(name), centre[2] + footprint_radius(name)))
        else:
            out.append(Obstacle(name, pos[:2], footprint_radius(name), pos[2] + height(name)))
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


def set_down_pose(around: list[Obstacle], xy0: np.ndarray, yaw0: float, arm: str, bottom: float, back_off: float,
                  may_yaw: bool = True) -> tuple[float, np.ndarray]:
    """(yaw about the vertical, table point) for setting down a righted cup whose hand, approach axis horizontal
    at heading ``yaw0``, is at ``xy0``: the cheapest pose whose footprint keeps SET_DOWN_GAP from ``around``; where
    none does, the one with the most room. ``may_yaw`` False keeps the heading (an upright cup in a horizontal
    hand: the wrist swings badly about the vertical)."""
    xy0 = np.asarray(xy0, dtype=float)[:2]
    b = base_xy(arm)
    grid = SET_DOWN_STEP * np.round(xy0 / SET_DOWN_STEP)
    spots = [xy0] + [grid + SET_DOWN_STEP * np.array([i, j]) for i in range(-2, 3) for j in range(-2, 3)]
    spots = [xy for xy in spots if float(np.linalg.norm(xy - xy0)) <= SET_DOWN_REACH]
    yaws = [yaw0] + ([math.radians(d) for d in range(-180, 180, 20)] if may_yaw else [])
    best: tuple[tuple[bool, float], float, np.ndarray] | None = None
    for yaw in yaws:
        dyaw = math.remainder(yaw - yaw0, 2 * math.pi)
        for xy in spots:
            off_radial = abs(math.remainder(yaw - math.atan2(xy[1] - b[1], xy[0] - b[0]), 2 * math.pi))
            if off_radial > MAX_OFF_RADIAL and dyaw != 0.0:
                continue
            gap = clearance(xy, yaw, back_off, bottom, around)
            # the cost grows with the distance from the hand (a metric), so a plan made again from part-way keeps
            # the goal it had
            cost = abs(dyaw) / math.radians(90) + float(np.linalg.norm(xy - xy0)) / SET_DOWN_STEP \
                + max(0.0, off_radial - OFF_RADIAL) / math.radians(10) + max(0.0, -reach_margin(arm, xy)) / 0.01
            key = (False, cost) if gap >= SET_DOWN_GAP else (True, -gap)
            if best is None or key < best[0]:
                best = (key, dyaw, xy)
    assert best is not None  # yaw0 at xy0 is always tried
    return best[1], best[2]
