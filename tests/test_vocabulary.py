"""The vocabulary file is the single source of subtask strings."""

import pytest

from trisystem import vocabulary


def test_every_string_unique_and_terminal_last():
    v = vocabulary.load()
    assert len(set(v.all_texts)) == len(v.all_texts)
    assert v.all_texts[-1] == v.terminal == "task completed"


def test_paper_phrasing_and_memory_strings():
    v = vocabulary.load()
    assert v.get("pick and place the large bowl").target == "plate"
    assert v.completed("pick and place the cup") == "pick and place the cup completed"
    assert v.memory_accident == "accident happened"
    assert v.memory_stagnation == "stagnation timeout"
    assert sum(s.recovery for s in v.subtasks) == 1


def test_arm_explicit_refines_a_base_subtask():
    v = vocabulary.load()
    for s in v.arm_explicit:
        assert s.arm in ("left", "right")
        assert v.base_of(s.text).base is None
        assert s.object == v.base_of(s.text).object


def test_unknown_subtask_and_task_are_named():
    v = vocabulary.load()
    with pytest.raises(KeyError, match="pick up the spoon"):
        v.get("pick up the spoon")
    with pytest.raises(FileNotFoundError, match="tidy"):
        vocabulary.load("tidy_up_the_moon")
