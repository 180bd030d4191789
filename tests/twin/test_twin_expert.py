"""The scripted expert: valid, stateless chunks; solved episodes; an oracle progress the Critic can rely on."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from robot_agent.twin import scene, task
from robot_agent.twin.env import TablewareEnv
from robot_agent.twin.episode import StepRecord, run_expert_episode
from robot_agent.twin.expert import HELD_MAX_OPENING, ExpertPlanner, Plan
from robot_agent.twin.scenarios import SCENARIOS
from trisystem.progress import N_STAG
from trisystem.vocabulary import Vocabulary


@pytest.fixture(scope="module")
def planner() -> ExpertPlanner:
    return ExpertPlanner()


def test_plan_chunk_is_valid_and_stateless(env: TablewareEnv, planner: ExpertPlanner, vocab: Vocabulary) -> None:
    obs = env.reset("scattered", 1)
    for text in (s.text for s in vocab.subtasks + vocab.arm_explicit):
        chunk = planner.plan_chunk(obs.state, obs.privileged, text, horizon=50)
        assert chunk.shape == (50, 14) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
        assert (chunk >= env.spec.lower - 1e-6).all() and (chunk <= env.spec.upper + 1e-6).all()
        again = planner.plan_chunk(obs.state, obs.privileged, text, horizon=50)
        np.testing.assert_array_equal(chunk, again)
    steps = np.abs(np.diff(chunk, axis=0))
    assert (steps <= env.spec.max_speed / env.spec.control_hz + 1e-6).all()  # within the safety clamp's speed
    assert planner.plan_chunk(obs.state, obs.privileged, vocab.terminal, horizon=7).shape == (7, 14)


def test_plan_chunk_rejects_bad_input(env: TablewareEnv, planner: ExpertPlanner) -> None:
    obs = env.reset("ordered", 0)
    with pytest.raises(ValueError, match="state"):
        planner.plan_chunk(np.zeros(13), obs.privileged, "pick and place the cup")
    with pytest.raises(ValueError, match="horizon"):
        planner.plan_chunk(obs.state, obs.privileged, "pick and place the cup", horizon=0)
    with pytest.raises(KeyError, match="not in"):
        planner.plan_chunk(obs.state, obs.privileged, "juggle the plate")


def test_a_state_a_push_drove_past_a_joint_limit_is_planned_but_no_robot_pose_is_not(
        env: TablewareEnv, planner: ExpertPlanner) -> None:
    obs = env.reset("fallen", 0)
    wrist = scene.joint_names().index("right_wrist_angle")
    pushed = obs.state.astype(np.float64)
    pushed[wrist] = env.spec.lower[wrist] - 0.19  # measured in a Fallen recording
    assert planner.plan_chunk(pushed, obs.privileged, "pick and place the cup").shape == (50, 14)
    pushed[wrist] = 100.0
    with pytest.raises(ValueError, match="right_wrist_angle"):
        planner.plan_chunk(pushed, obs.privileged, "pick and place the cup")


def test_ordered_episode_succeeds_with_sound_progress(env: TablewareEnv, planner: ExpertPlanner,
                                                      vocab: Vocabulary) -> None:
    records: list[tuple[str, float, bool, np.ndarray]] = []

    def on_step(r: StepRecord) -> None:
        p = task.subtask_progress(r.subtask, r.truth, r.state, vocab)
        records.append((r.subtask, p, task.subtask_succeeded(r.subtask, r.truth, vocab), r.state))

    result = run_expert_episode(env, "ordered", 0, on_step=on_step, planner=planner, vocab=vocab)
    assert result.success and len(records) == result.steps
    assert [s.outcome for s in result.segments] == ["completed"] * 3
    assert [s.subtask for s in result.segments] == [s.text for s in vocab.subtasks[:3]]
    for seg in result.segments:
        values = np.array([p for _, p, _, _ in records[seg.start:seg.end]])
        assert (values < 0.95).all()  # completion is only reached at the segment's end (the frame after)
        # a new maximum at least every N_STAG ticks: stagnation does not fire on a working expert
        best, since = -1.0, 0
        for v in values:
            best, since = (v, 0) if v > best + 1e-6 else (best, since + 1)
            assert since < N_STAG
    assert result.subtask_index.shape == (result.steps,) and not result.anomaly.any()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_expert_solves_nearly_every_seed(env: TablewareEnv, planner: ExpertPlanner, scenario: str) -> None:
    # a rate, not every seed: the contacts are chaotic, and a knock that sends a cup beyond reach ends an episode
    failed = [seed for seed in range(10) if not run_expert_episode(env, scenario, seed, planner=planner).success]
    assert len(failed) <= 1, (scenario, failed)


@pytest.mark.slow
def test_arm_explicit_subtasks_are_served_by_the_named_arm(env: TablewareEnv, planner: ExpertPlanner,
                                                          vocab: Vocabulary) -> None:
    from robot_agent.twin.episode import EpisodeConfig

    result = run_expert_episode(env, "left_cup", 0, planner=planner, vocab=vocab,
                                config=EpisodeConfig(arm_explicit=True))
    assert result.success
    assert all(vocab.get(s.subtask).arm for s in result.segments)


def _run_until(env: TablewareEnv, planner: ExpertPlanner, subtask: str, done: Callable[[], bool],
               steps: int) -> None:
    """Execute ``subtask`` in chunks of 10, stopped at the first tick ``done`` holds (at most ``steps`` ticks)."""

    def plan() -> Iterator[np.ndarray]:
        while True:
            yield from planner.plan_chunk(env.state(), env.truth(), subtask, 10)

    for a in itertools.islice(plan(), steps):
        env.step(a)
        if done():
            return


def _run_chunks(env: TablewareEnv, planner: ExpertPlanner, subtask: str, chunks: int) -> None:
    """Execute ``chunks`` chunks of 25 of ``subtask``."""
    for _ in range(chunks):
        for a in planner.plan_chunk(env.state(), env.truth(), subtask, 25):
            env.step(a)


def test_an_object_placed_but_still_gripped_is_let_go_not_carried_off(env: TablewareEnv, planner: ExpertPlanner,
                                                                      vocab: Vocabulary) -> None:
    """A Critic may call the large bowl done once it rests on the plate, before the release; the next subtask's
    plan (here served by the other arm) must open that gripper in place, not park the bowl off the plate."""
    large, small = (s.text for s in vocab.subtasks[:2])
    env.reset("scattered", 1)
    arm = task.subtask_arm(vocab.get(large), env.truth(), env.state())
    grip = 7 * scene.ARMS.index(arm) + 6

    def placed_but_gripped() -> bool:
        return task.large_bowl_on_plate(env.truth()) and env.state()[grip] < HELD_MAX_OPENING

    _run_until(env, planner, large, placed_but_gripped, 600)  # the first tick the Critic could call it done
    assert placed_but_gripped()
    assert task.subtask_arm(vocab.get(small), env.truth(), env.state()) != arm  # the other arm takes over
    _run_chunks(env, planner, small, 4)
    assert task.large_bowl_on_plate(env.truth())
    assert env.state()[grip] > HELD_MAX_OPENING  # let go


def test_a_righted_cup_still_gripped_is_let_go_not_carried_off(env: TablewareEnv, planner: ExpertPlanner,
                                                                vocab: Vocabulary) -> None:
    """A Critic may call the righting done once the cup stands, before the release; the next subtask's plan must
    open that gripper where it is, not carry the cup to the parking spot (it dragged it 10 cm and tipped it)."""
    right = next(s.text for s in vocab.subtasks if s.recovery)
    large = vocab.subtasks[0].text
    env.reset("fallen", 1500)
    for _ in range(400):  # until the push has knocked the cup over
        env.step(env.state())
        if task.fallen_objects(env.truth()):
            break
    (cup,) = task.fallen_objects(env.truth())
    grip = 7 * scene.ARMS.index(task.subtask_arm(vocab.get(right), env.truth(), env.state())) + 6

    def righted_but_gripped() -> bool:
        pose = env.truth().pose(cup)
        return (task.tilt_of(pose.quaternion) <= task.UPRIGHT_TILT and pose.position[2] < 0.02
                and env.state()[grip] < HELD_MAX_OPENING)

    _run_until(env, planner, right, righted_but_gripped, 800)  # the first tick the Critic could call it done
    assert righted_but_gripped()
    where = np.array(env.truth().pose(cup).position[:2])
    _run_chunks(env, planner, large, 6)
    pose = env.truth().pose(cup)
    assert task.tilt_of(pose.quaternion) <= task.UPRIGHT_TILT
    assert np.linalg.norm(np.array(pose.position[:2]) - where) < 0.01
    assert env.state()[grip] > HELD_MAX_OPENING  # let go


@pytest.mark.parametrize("seed", [1500, 1504])
def test_righting_a_cup_leaves_the_other_standing(env: TablewareEnv, planner: ExpertPlanner, seed: int) -> None:
    # dev seeds on which the expert, turning the cup where it lay, tipped the other cup with its gripper housing
    result = run_expert_episode(env, "fallen", seed, planner=planner)
    assert result.success
    assert [s.fault for s in result.segments if s.fault in ("push", "knocked_over")] == ["push"]


class _RecordingPlanner(ExpertPlanner):
    """The expert, keeping every chunk it plans."""

    def __init__(self) -> None:
        super().__init__()
        self.chunks: list[np.ndarray] = []

    def plan(self, *args: Any, **kwargs: Any) -> Plan:
        plan = super().plan(*args, **kwargs)
        self.chunks.append(plan.actions)
        return plan


def test_a_righting_keeps_within_the_robots_top_joint_speed(env: TablewareEnv) -> None:
    # Turning the cup passes the wrist near its singularity, where an unlimited IK flips forearm roll and wrist
    # rotate in one step; the robot's safety filter would clamp that, so it would not do what the demonstration shows.
    planner = _RecordingPlanner()
    assert run_expert_episode(env, "fallen", 1501, planner=planner).success
    top = env.spec.max_speed / env.spec.control_hz + 1e-6
    assert all((np.abs(np.diff(chunk, axis=0)) <= top).all() for chunk in planner.chunks)
