"""Scenario layouts: valid (no overlap, no interpenetration, reachable), seeded, restricted when asked."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from robot_agent.twin import geometry, task
from robot_agent.twin.env import TablewareEnv
from robot_agent.twin.scenarios import RIGHT_CUP_X, SCENARIOS, LayoutOptions, generate, solvable
from robot_agent.twin.tableware import CUPS, OBJECTS, footprint_radius


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_layouts_are_valid_and_seeded(scenario: str) -> None:
    for seed in range(10):
        layout = generate(scenario, seed)
        assert layout == generate(scenario, seed)
        assert set(layout.poses) == set(OBJECTS)
        assert solvable(layout.poses)
        for i, a in enumerate(OBJECTS):
            pa = np.array(layout.poses[a][:2])
            assert geometry.reachable_by_any(pa)
            for b in OBJECTS[i + 1:]:
                gap = np.linalg.norm(pa - np.array(layout.poses[b][:2])) - footprint_radius(a) - footprint_radius(b)
                assert gap > 0.02, (scenario, seed, a, b)
        assert (layout.push is not None) == (scenario == "fallen")
    assert generate(scenario, 0) != generate(scenario, 1)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_reset_has_no_interpenetration_and_objects_rest(env: TablewareEnv, scenario: str) -> None:
    for seed in (0, 1, 2):
        env.reset(scenario, seed)
        m, d = env.model, env.data
        for i in range(d.ncon):
            c = d.contact[i]
            assert c.dist > -0.002, (m.geom(c.geom1).name, m.geom(c.geom2).name, c.dist)
        truth = env.truth()
        for o in truth.objects:
            assert abs(o.position[2]) < 0.003 and task.tilt_of(o.quaternion) < math.radians(2)
        assert not truth.task_success and not truth.fallen_objects


def test_same_seed_same_episode_state(env: TablewareEnv) -> None:
    def run() -> np.ndarray:
        env.reset("scattered", 3)
        a = env.spec.home.copy()
        a[1] += 0.2
        for _ in range(10):
            env.step(a)
        return env.data.qpos.copy()

    np.testing.assert_array_equal(run(), run())
    assert mujoco.mj_version() >= 3008


def test_left_cup_is_out_of_the_right_arms_reach() -> None:
    for seed in range(10):
        layout = generate("left_cup", seed)
        for cup in CUPS:
            assert not geometry.reaches("right", np.array(layout.poses[cup][:2]))


def test_collection_restricts_cups_to_the_right() -> None:
    for scenario in ("ordered", "scattered", "fallen"):
        for seed in range(10):
            layout = generate(scenario, seed, LayoutOptions(cups_right_only=True))
            for cup in CUPS:
                assert layout.poses[cup][0] >= RIGHT_CUP_X[0] - 1e-9
                assert task.choose_arm([np.array(layout.poses[c][:2]) for c in CUPS]) == "right"


def test_bad_scenario_or_seed_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        generate("messy", 0)
    with pytest.raises(ValueError, match="seed"):
        generate("ordered", -1)
