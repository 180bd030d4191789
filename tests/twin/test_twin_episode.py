"""Episodes with the Fallen push and with injected faults: detected, labelled, recovered."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.twin.env import TablewareEnv
from robot_agent.twin.episode import EpisodeConfig, StepRecord, run_expert_episode
from robot_agent.twin.faults import FaultConfig
from trisystem.vocabulary import Vocabulary


def _check_labels(result, vocab: Vocabulary) -> None:
    n = result.steps
    assert len(result.subtasks) == n == len(result.faults) == result.anomaly.shape[0] == result.states.shape[0]
    assert [vocab.all_texts[i] for i in result.subtask_index] == result.subtasks
    covered = np.zeros(n, dtype=int)
    for s in result.segments:
        covered[s.start:s.end] += 1
        assert set(result.subtasks[s.start:s.end]) == {s.subtask}
        assert result.anomaly[s.start:s.end].all() == s.anomaly
    assert (covered == 1).all()


def test_fallen_push_is_detected_and_recovered(env: TablewareEnv, vocab: Vocabulary) -> None:
    # seed 0 is pushed during the second subtask and righted by frame ~490
    result = run_expert_episode(env, "fallen", 0, vocab=vocab, config=EpisodeConfig(max_steps=540))
    _check_labels(result, vocab)
    assert result.push_frame is not None
    pushed = [s for s in result.segments if s.fault == "push"]
    assert pushed and pushed[0].anomaly and pushed[0].start <= result.push_frame < pushed[0].end
    after = result.segments[result.segments.index(pushed[0]) + 1]
    assert vocab.get(after.subtask).recovery and after.outcome == "completed"
    assert result.anomaly[pushed[0].start:pushed[0].end].all() and not result.anomaly[after.start:].any()


def test_same_seed_same_episode(env: TablewareEnv) -> None:
    cfg = EpisodeConfig(max_steps=250)  # seed 2's push comes at frame ~130
    a = run_expert_episode(env, "fallen", 2, config=cfg)
    b = run_expert_episode(env, "fallen", 2, config=cfg)
    assert a.steps == b.steps and a.push_frame == b.push_frame
    np.testing.assert_array_equal(a.actions, b.actions)


def test_missed_grasp_is_an_anomaly_then_retried(env: TablewareEnv, vocab: Vocabulary) -> None:
    frames: list[int] = []

    def on_step(r: StepRecord) -> None:
        frames.append(r.frame_index)
        assert r.images == {}  # rendering is off in this env

    result = run_expert_episode(env, "ordered", 1, faults=FaultConfig(rate=1.0, kinds=("missed_grasp",)),
                                on_step=on_step, vocab=vocab, config=EpisodeConfig(max_steps=260))
    _check_labels(result, vocab)
    assert frames == list(range(result.steps))
    first = result.segments[0]
    assert first.anomaly and first.fault == "missed_grasp"
    assert result.segments[1].subtask == first.subtask and result.segments[1].outcome == "completed"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["drop", "hesitation", "jitter"])
def test_other_faults(env: TablewareEnv, vocab: Vocabulary, kind: str) -> None:
    result = run_expert_episode(env, "ordered", 0, faults=FaultConfig(rate=1.0, kinds=(kind,)), vocab=vocab)
    _check_labels(result, vocab)
    assert kind in result.faults
    if kind == "drop":
        assert result.segments[0].anomaly and result.segments[0].fault == "drop"
        assert result.success
    if kind == "hesitation":
        assert not result.anomaly.any() and result.success


def test_fault_config_is_validated() -> None:
    with pytest.raises(ValueError, match="rate"):
        FaultConfig(rate=1.5)
    with pytest.raises(ValueError, match="unknown fault"):
        FaultConfig(kinds=("sneeze",))


def test_parked_arms_after_a_completion(env: TablewareEnv, vocab: Vocabulary) -> None:
    cfg = EpisodeConfig(max_steps=420, park_rate=1.0, park_frames=(30, 30))
    result = run_expert_episode(env, "ordered", 0, vocab=vocab, config=cfg)
    _check_labels(result, vocab)
    segs = result.segments
    assert segs[0].outcome == "completed" and len(segs) >= 3
    # each attempt after a completion opens with the park, under its own subtask's label
    parked = [t for t, f in enumerate(result.faults) if f == "park"]
    starts = [b.start for a, b in zip(segs, segs[1:], strict=False) if a.outcome == "completed"]
    assert parked == [t for s in starts for t in range(s, min(s + 30, result.steps))]
    assert result.subtasks[starts[0]] == segs[1].subtask != segs[0].subtask
    # both arms driven back towards where they started
    home = result.states[0]
    first = range(starts[0], starts[0] + 30)
    assert np.abs(result.states[first[-1]] - home).max() < np.abs(result.states[first[0]] - home).max()
    assert np.abs(result.states[first[-1]][:6] - home[:6]).max() < 0.1


def test_a_stalled_attempt_is_reset_to_home_parked_and_resumed(env: TablewareEnv, vocab: Vocabulary) -> None:
    # every attempt is cut short 60 frames in by the runtime's reset, parked 20 frames, then resumed
    cfg = EpisodeConfig(max_steps=500, stall_rate=1.0, stall_after=(60, 60), park_frames=(20, 20))
    result = run_expert_episode(env, "ordered", 0, vocab=vocab, config=cfg)
    _check_labels(result, vocab)
    first = result.segments[0]
    parked = [t for t, f in enumerate(result.faults) if f == "park"]
    assert parked and parked[0] == first.start + 60
    run = [t for t in parked if t < first.end]
    assert run == list(range(run[0], run[-1] + 1))  # one reset, its frames in a row, under the attempt's label
    assert {result.subtasks[t] for t in run} == {first.subtask}
    # the arms reach home (the reset's speed) and stay there, then the expert goes on with the same subtask
    home = env.spec.home
    assert np.abs(result.states[run[-1]] - home).max() < 1e-2
    assert np.abs(result.states[run[-1] + 1] - home).max() < 1e-2
    assert result.subtasks[run[-1] + 1] == first.subtask
    assert first.outcome == "completed" and first.end > run[-1] + 1


def test_a_cup_knocked_beside_the_subtask_may_lie_until_it_is_done(env: TablewareEnv, vocab: Vocabulary) -> None:
    # seed 0's push (second subtask) with late righting: the attempt goes on to its completion, then the cup
    result = run_expert_episode(env, "fallen", 0, vocab=vocab, config=EpisodeConfig(max_steps=800,
                                                                                   late_right_rate=1.0))
    _check_labels(result, vocab)
    pushed = [s for s in result.segments if s.fault == "push"]
    assert pushed and result.push_frame is not None and pushed[0].start <= result.push_frame < pushed[0].end
    assert pushed[0].outcome == "completed" and not vocab.get(pushed[0].subtask).recovery
    assert not result.anomaly.any()
    after = result.segments[result.segments.index(pushed[0]) + 1]
    assert vocab.get(after.subtask).recovery and after.outcome == "completed"
    # the frames from the cup's fall to the completion keep the push's label
    fell = result.faults.index("push")
    assert result.push_frame <= fell and set(result.faults[fell:pushed[0].end]) == {"push"}


def test_episode_config_is_validated() -> None:
    with pytest.raises(ValueError, match="park_rate"):
        EpisodeConfig(park_rate=2.0)
    with pytest.raises(ValueError, match="park_frames"):
        EpisodeConfig(park_frames=(10, 5))
    with pytest.raises(ValueError, match="stall_rate"):
        EpisodeConfig(stall_rate=-0.1)
    with pytest.raises(ValueError, match="late_right_rate"):
        EpisodeConfig(late_right_rate=-0.1)
