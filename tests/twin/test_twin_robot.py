"""TwinRobot: the Robot interface over the twin, safe for a capture thread beside the control thread."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from robot_agent.twin.env import TwinConfig
from robot_agent.twin.robot import TwinRobot


def test_observe_from_a_thread_while_acting() -> None:
    robot = TwinRobot(TwinConfig(render=True))
    try:
        frames: list[np.ndarray] = []
        errors: list[BaseException] = []

        def capture() -> None:
            try:
                for _ in range(8):
                    frames.append(robot.observe().images["cam_high"])
            except BaseException as e:  # noqa: BLE001 - reported by the assertion below
                errors.append(e)

        t = threading.Thread(target=capture)
        t.start()
        target = robot.spec.home.copy()
        for i in range(20):
            target[0] = 0.02 * i
            robot.apply_action(target)
        t.join(timeout=60)
        assert not errors and len(frames) == 8
        assert all(f.shape == (224, 224, 3) for f in frames)
        np.testing.assert_allclose(robot.last_command, target)
    finally:
        robot.close()


def test_start_episode_while_a_capture_thread_renders() -> None:
    """A new layout renders its first frame: it must wait for a capture in progress (one GL context)."""
    robot = TwinRobot(TwinConfig(render=True))
    try:
        errors: list[BaseException] = []
        done = threading.Event()

        def capture() -> None:
            try:
                while not done.is_set():
                    robot.observe()
            except BaseException as e:  # noqa: BLE001 - reported by the assertion below
                errors.append(e)

        t = threading.Thread(target=capture)
        t.start()
        for seed in range(3):
            robot.start_episode("ordered", seed)
        done.set()
        t.join(timeout=60)
        assert not errors, errors
    finally:
        robot.close()


def test_reset_to_home_is_smooth_and_arrives() -> None:
    robot = TwinRobot(TwinConfig(render=False), scenario="scattered", seed=2)
    try:
        away = robot.spec.home.copy()
        away[[1, 9]] += 0.4
        for _ in range(30):
            robot.apply_action(away)
        steps_before = robot.env.steps
        robot.reset_to_home()
        np.testing.assert_allclose(robot.observe().state, robot.spec.home, atol=5e-3)
        assert robot.env.steps - steps_before >= 0.4 / (robot.spec.max_speed[1] / robot.spec.control_hz)
    finally:
        robot.close()


def test_bad_action_is_refused_and_nothing_moves() -> None:
    robot = TwinRobot(TwinConfig(render=False))
    try:
        before = robot.env.data.qpos.copy()
        with pytest.raises(ValueError, match="NaN"):
            robot.apply_action(np.full(14, np.nan))
        with pytest.raises(ValueError, match="shape"):
            robot.apply_action(np.zeros(7))
        np.testing.assert_array_equal(before, robot.env.data.qpos)
        robot.start_episode("left_cup", 4)
        assert robot.observe().privileged.scenario == "left_cup"
    finally:
        robot.close()
    with pytest.raises(RuntimeError, match="closed"):
        robot.observe()
