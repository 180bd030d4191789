"""The safety filter: refusal of NaN/inf and wrong sizes, clamping to joint limits and maximum joint speed."""

import numpy as np
import pytest

from robot_agent.safety import ActionRejected, SafetyFilter


@pytest.fixture
def safety(robot) -> SafetyFilter:
    return SafetyFilter(robot.spec, dt=0.05)  # 2 rad/s -> 0.1 per tick


def test_in_range_action_passes_unchanged(safety: SafetyFilter) -> None:
    a = np.full(14, 0.05, dtype=np.float32)
    out = safety.clamp(a, np.zeros(14))
    assert not out.limited
    np.testing.assert_allclose(out.command, a, atol=1e-7)


def test_clamps_to_joint_limits(safety: SafetyFilter) -> None:
    prev = np.full(14, 1.95)
    prev[[6, 13]] = 0.95
    out = safety.clamp(np.full(14, 5.0), prev)
    assert out.limited
    assert out.command.max() <= 2.0 + 1e-6
    assert out.command[6] == pytest.approx(1.0) and out.command[13] == pytest.approx(1.0)


def test_clamps_to_max_joint_speed(safety: SafetyFilter) -> None:
    out = safety.clamp(np.full(14, 1.0), np.zeros(14))
    assert out.limited
    np.testing.assert_allclose(out.command, 0.1, atol=1e-6)
    out = safety.clamp(np.full(14, -1.0), np.full(14, 0.5))
    np.testing.assert_allclose(out.command[:6], 0.4, atol=1e-6)


def test_previous_outside_limits_moves_back_at_speed(safety: SafetyFilter) -> None:
    prev = np.zeros(14)
    prev[0] = 2.5  # e.g. a pose measured outside the nominal limits at start-up
    out = safety.clamp(np.zeros(14), prev)
    assert out.command[0] == pytest.approx(2.4)


@pytest.mark.parametrize("bad, match", [
    (np.full(14, np.nan), "NaN or inf at joints"),
    (np.r_[np.zeros(13), np.inf], r"NaN or inf at joints \['j13'\]"),
    (np.zeros(13), r"shape \(13,\), \(14,\) expected"),
    (np.zeros((2, 14)), "shape"),
    (np.array(["a"] * 14), "not numeric"),
])
def test_refuses_bad_actions(safety: SafetyFilter, bad: np.ndarray, match: str) -> None:
    with pytest.raises(ActionRejected, match=match):
        safety.clamp(bad, np.zeros(14))


def test_validate_chunk_names_the_bad_row(safety: SafetyFilter) -> None:
    c = np.zeros((50, 14), dtype=np.float32)
    c[17, 3] = np.nan
    with pytest.raises(ActionRejected, match="chunk row 17"):
        safety.validate_chunk(c)
    with pytest.raises(ActionRejected, match="chunk: shape"):
        safety.validate_chunk(np.zeros((50, 13)))
    with pytest.raises(ActionRejected, match="chunk: shape"):
        safety.validate_chunk(np.zeros((0, 14)))


def test_spec_is_checked(robot) -> None:
    spec = robot.spec
    bad = type(spec)(joint_names=spec.joint_names, lower=spec.upper, upper=spec.lower, home=spec.home,
                     max_speed=spec.max_speed)
    with pytest.raises(ValueError, match="lower limit exceeds"):
        SafetyFilter(bad)
