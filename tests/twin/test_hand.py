"""The hand's footprint with a horizontal approach, and the tableware it must keep clear of."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.twin import hand
from robot_agent.twin.env import TablewareEnv


def _cup_at(x: float, y: float) -> hand.Obstacle:
    return hand.Obstacle("cup_a", np.array([x, y]), 0.028, 0.08)


def test_clearance_is_measured_to_the_footprint_behind_the_fingers() -> None:
    # approach along +x: the housing and the back-off lie behind (negative x), 15 cm wide across
    behind = _cup_at(-0.1, 0.0)
    assert hand.clearance(np.zeros(2), 0.0, 0.08, 0.0, [behind]) < 0.0
    # turned the other way, the same cup lies beyond the fingertips
    assert hand.clearance(np.zeros(2), math.pi, 0.08, 0.0, [behind]) == pytest.approx(0.1 - hand.FRONT - 0.028)
    beside = _cup_at(-0.1, 0.2)
    assert hand.clearance(np.zeros(2), 0.0, 0.08, 0.0, [beside]) == pytest.approx(0.2 - hand.HALF_WIDTH - 0.028)
    # an object lower than the hand's bottom is passed over
    assert hand.clearance(np.zeros(2), 0.0, 0.08, 0.09, [behind]) == math.inf


def test_obstacles_are_the_other_objects_that_rest(env: TablewareEnv) -> None:
    obs = env.reset("ordered", 0)
    around = {ob.name: ob for ob in hand.obstacles(obs.privileged, "cup_a")}
    assert set(around) == {"plate", "large_bowl", "small_bowl", "cup_b"}
    assert around["cup_b"].top == pytest.approx(0.08, abs=0.005)
    assert around["plate"].top < 0.02
