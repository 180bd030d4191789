"""Keyframe proposal on constructed trajectories."""

import numpy as np
import pytest

from annotation.keyframes import (
    PRIORITY_GRIPPER,
    PRIORITY_RDP,
    Candidate,
    KeyframeConfig,
    gripper_events,
    min_gap_filter,
    propose_keyframes,
    rdp_waypoints,
)


def _line(a, b, n):
    return np.linspace(a, b, n)


def test_straight_line_gives_only_its_ends():
    path = _line([0, 0, 0], [0.4, 0.1, 0.2], 200)
    assert rdp_waypoints(path, 0.01).tolist() == [0, 199]


def test_known_corner_is_kept():
    path = np.vstack([_line([0, 0, 0], [0.3, 0, 0], 100), _line([0.3, 0, 0], [0.3, 0.3, 0], 101)[1:]])
    assert rdp_waypoints(path, 0.01).tolist() == [0, 99, 199]


def test_small_wiggle_below_epsilon_is_dropped():
    path = _line([0, 0, 0], [0.5, 0, 0], 200)
    path[100, 1] += 0.004  # 4 mm of jitter
    assert rdp_waypoints(path, 0.01).tolist() == [0, 199]


def test_pause_makes_a_space_time_corner():
    rest = np.zeros((100, 3))
    move = _line([0, 0, 0], [0.3, 0, 0], 100)
    path = np.vstack([rest, move])
    assert rdp_waypoints(path, 0.02).tolist() == [0, 199]  # in space alone the pause is invisible
    assert any(abs(i - 99) <= 2 for i in rdp_waypoints(path, 0.02, time_scale=0.002)[1:-1])


def test_bad_paths_are_named():
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        rdp_waypoints(np.zeros((5, 2)), 0.01)
    with pytest.raises(ValueError, match="NaN"):
        rdp_waypoints(np.full((5, 3), np.nan), 0.01)


def test_gripper_hysteresis_turns_chatter_into_one_event():
    g = np.r_[np.ones(20), np.linspace(1, 0.3, 10), 0.3 + 0.1 * (np.arange(20) % 2), np.zeros(10),
              np.linspace(0, 1, 10), np.ones(10)]
    events = gripper_events(g, 0.35, 0.65)
    assert [k for _, k in events] == ["close", "open"]
    assert 20 <= events[0][0] <= 30


def test_gripper_band_must_be_ordered():
    with pytest.raises(ValueError, match="close_below"):
        gripper_events(np.ones(3), 0.7, 0.3)


def test_close_candidates_merge_keeping_the_stronger():
    cands = [Candidate(100, "rdp:left", PRIORITY_RDP), Candidate(110, "close:left", PRIORITY_GRIPPER),
             Candidate(125, "rdp:left", PRIORITY_RDP), Candidate(200, "rdp:left", PRIORITY_RDP)]
    kept = min_gap_filter(cands, 30)
    assert [c.frame for c in kept] == [110, 200]
    assert all(b.frame - a.frame >= 30 for a, b in zip(kept, kept[1:], strict=False))


def test_propose_keyframes_unions_arms_and_gripper():
    n = 300
    left = np.vstack([_line([0, 0, 0], [0.2, 0, 0], 150), _line([0.2, 0, 0], [0.2, 0.2, 0], 150)])
    right = np.zeros((n, 3))
    g_left = np.r_[np.ones(200), np.zeros(100)]
    kfs = propose_keyframes({"left": left, "right": right}, {"left": g_left, "right": np.ones(n)},
                            KeyframeConfig(time_scale=0.0))
    frames = [c.frame for c in kfs]
    assert frames[0] == 0 and frames[-1] == n - 1
    assert any(abs(f - 149) <= 1 for f in frames) and 200 in frames


def test_mismatched_lengths_are_named():
    with pytest.raises(ValueError, match="one length"):
        propose_keyframes({"left": np.zeros((10, 3))}, {"left": np.ones(9)})
