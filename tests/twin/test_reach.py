"""The Cartesian moves of scripted motions (``reach.Reacher``): bounded linear and angular speed."""

from __future__ import annotations

import math

import numpy as np

from robot_agent.twin import kinematics, rotations, scene
from robot_agent.twin.reach import TURN_SPEED, Reacher


def test_a_turn_in_place_is_spread_over_steps_at_the_turn_speed() -> None:
    reach = Reacher()
    start = kinematics.grasp_frames(scene.HOME)["right"]
    turned = rotations.axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2) @ start.rotation
    acts = reach.move(scene.HOME, "right", start.position, turned, start.gripper, speed=0.1)
    assert len(acts) >= math.ceil(math.pi / 2 / TURN_SPEED * scene.CONTROL_HZ)  # not one step for a quarter turn
    steps = np.abs(np.diff(np.array([scene.HOME, *acts]), axis=0)).max()
    assert steps < 0.15  # rad per 50 ms step, at most
    end = kinematics.grasp_frames(acts[-1])["right"]
    assert rotations.angle_between(end.rotation, turned) < 0.1
    assert np.linalg.norm(end.position - start.position) < 0.01
