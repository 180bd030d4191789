"""Task truth on constructed states: success checks, fallen detection, the oracle Brain and Critic."""

from __future__ import annotations

import math

import numpy as np

from robot_agent.twin import scene, task
from robot_agent.twin.tableware import PLATE
from trisystem.observation import ObjectPose, PrivilegedTruth
from trisystem.vocabulary import Vocabulary


def _q_tilt(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _truth(**poses: tuple) -> PrivilegedTruth:
    base = {"plate": (-0.25, 0.3, 0.0), "large_bowl": (-0.05, 0.3, 0.0), "small_bowl": (0.1, 0.3, 0.0),
            "cup_a": (0.2, 0.3, 0.0), "cup_b": (0.3, 0.3, 0.0)}
    quats = {}
    for name, p in poses.items():
        base[name] = p[:3]
        if len(p) > 3:
            quats[name] = p[3]
    return PrivilegedTruth(scenario="ordered", objects=tuple(
        ObjectPose(n, tuple(map(float, p)), quats.get(n, (1.0, 0.0, 0.0, 0.0))) for n, p in base.items()))


def _goal() -> PrivilegedTruth:
    return _truth(large_bowl=(-0.25, 0.3, PLATE.thickness), small_bowl=(-0.25, 0.3, PLATE.thickness + task.NEST_SMALL),
                  cup_a=(0.3, 0.3, task.NEST_CUP))


def test_goal_state_succeeds_and_start_does_not() -> None:
    assert task.task_succeeded(_goal())
    assert all(task.goal_checks(_goal()).values())
    start = _truth()
    assert not task.task_succeeded(start) and not any(task.goal_checks(start).values())


def test_each_goal_fails_when_its_object_is_off() -> None:
    g = {o.name: o.position for o in _goal().objects}
    off_plate = _truth(large_bowl=(-0.25 + 0.06, 0.3, PLATE.thickness), small_bowl=g["small_bowl"], cup_a=g["cup_a"])
    assert not task.large_bowl_on_plate(off_plate)
    floating = _truth(large_bowl=g["large_bowl"], small_bowl=(-0.25, 0.3, 0.06), cup_a=g["cup_a"])
    assert task.large_bowl_on_plate(floating) and not task.small_bowl_in_large(floating)
    beside = _truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"], cup_a=(0.33, 0.3, task.NEST_CUP))
    assert not task.cup_in_cup(beside) and not task.task_succeeded(beside)
    tilted = _truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"], cup_a=(0.3, 0.3, task.NEST_CUP,
                                                                                   _q_tilt(math.radians(40))))
    assert not task.cup_in_cup(tilted)
    other_way = _truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"], cup_b=(0.2, 0.3, task.NEST_CUP))
    assert task.cup_in_cup(other_way)


def test_fallen_detector_threshold() -> None:
    assert task.fallen_objects(_truth(cup_b=(0.3, 0.3, 0.02, _q_tilt(math.radians(85))))) == ["cup_b"]
    assert task.fallen_objects(_truth(cup_b=(0.3, 0.3, 0.0, _q_tilt(math.radians(61))))) == ["cup_b"]
    assert task.fallen_objects(_truth(cup_b=(0.3, 0.3, 0.0, _q_tilt(math.radians(50))))) == []
    assert task.fallen_objects(_truth()) == []
    fallen_goal = _truth(large_bowl=(-0.25, 0.3, PLATE.thickness), cup_a=(0.3, 0.3, task.NEST_CUP),
                         small_bowl=(-0.25, 0.3, PLATE.thickness + task.NEST_SMALL, _q_tilt(math.radians(90))))
    assert not task.task_succeeded(fallen_goal)


def test_next_subtask_follows_the_goal_order(vocab: Vocabulary) -> None:
    large, small, cup, recovery = (s.text for s in vocab.subtasks)
    assert task.next_subtask(_truth(), "", vocab) == large
    assert task.next_subtask(_truth(large_bowl=(-0.25, 0.3, PLATE.thickness)), "", vocab) == small
    g = {o.name: o.position for o in _goal().objects}
    assert task.next_subtask(_truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"]), "", vocab) == cup
    assert task.next_subtask(_goal(), "", vocab) == vocab.terminal
    # a fallen cup comes first, whatever else is left
    assert task.next_subtask(_truth(cup_a=(0.2, 0.3, 0.02, _q_tilt(math.radians(80)))), "", vocab) == recovery


def test_arm_explicit_phrasing(vocab: Vocabulary) -> None:
    text = task.next_subtask(_truth(), "", vocab, arm_explicit=True)
    assert vocab.get(text).base == vocab.subtasks[0].text and vocab.get(text).arm in ("left", "right")
    g = {o.name: o.position for o in _goal().objects}
    cup_text = task.next_subtask(_truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"]), "", vocab, True)
    sub = vocab.get(cup_text)
    assert sub.arm == "right" and sub.side in ("left", "right")  # cups at x 0.2 / 0.3: the right arm's side
    left = _truth(large_bowl=g["large_bowl"], small_bowl=g["small_bowl"], cup_a=(-0.4, 0.3, 0.0),
                  cup_b=(-0.3, 0.35, 0.0))
    assert vocab.get(task.next_subtask(left, "", vocab, True)).arm == "left"


def test_subtask_progress_levels(vocab: Vocabulary) -> None:
    large = vocab.subtasks[0].text
    home = scene.HOME.astype(np.float32)
    start = task.subtask_progress(large, _truth(), home, vocab)
    assert 0.0 <= start < 0.3
    done = _truth(large_bowl=(-0.25, 0.3, PLATE.thickness))
    assert task.subtask_progress(large, done, home, vocab) >= 0.96  # placed, released, arm at home
    assert task.subtask_progress(vocab.terminal, _goal(), home, vocab) == 1.0
