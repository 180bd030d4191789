"""Bad actions are refused with a clear message and leave the simulation untouched; good ones are tracked."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.twin.env import TablewareEnv


def _snapshot(env: TablewareEnv) -> tuple[np.ndarray, ...]:
    d = env.data
    return d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), np.array([d.time, env.steps])


@pytest.mark.parametrize(("action", "message"), [
    (np.zeros(13), r"shape \(13,\)"),
    (np.zeros((2, 14)), r"shape \(2, 14\)"),
    (np.array(["a"] * 14), "dtype"),
    (np.where(np.arange(14) == 3, np.nan, 0.0), "NaN or inf at .*left_forearm_roll"),
    (np.where(np.arange(14) == 13, np.inf, 0.0), "NaN or inf at .*right_gripper"),
])
def test_bad_action_rejected_state_unchanged(env: TablewareEnv, action: np.ndarray, message: str) -> None:
    env.reset("ordered", 0)
    env.step(env.spec.home)
    before = _snapshot(env)
    with pytest.raises(ValueError, match=message):
        env.step(action)
    for a, b in zip(before, _snapshot(env), strict=True):
        np.testing.assert_array_equal(a, b)


def test_step_advances_one_control_period_and_tracks(env: TablewareEnv) -> None:
    env.reset("ordered", 0)
    t0 = env.sim_time
    target = env.spec.home.copy()
    target[0] += 0.3
    target[6] = 0.5
    for _ in range(20):
        env.step(target)
    assert env.sim_time - t0 == pytest.approx(20 * 0.05)
    np.testing.assert_allclose(env.state()[:6], target[:6], atol=2e-3)
    assert env.state()[6] == pytest.approx(0.5, abs=0.02)


def test_out_of_range_targets_are_clipped(env: TablewareEnv) -> None:
    env.reset("ordered", 0)
    target = env.spec.home.copy()
    target[6] = 5.0
    env.step(target)
    assert env.state()[6] <= 1.0 + 1e-6
