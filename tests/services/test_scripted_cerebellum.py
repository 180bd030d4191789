"""The scripted Cerebellum on loopback with real twin observations, alone and in a loop with the oracle Critic."""

from __future__ import annotations

import os
from collections.abc import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import grpc  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from service_doubles import channel, wire  # noqa: E402

from robot_agent.twin.env import TablewareEnv, TwinConfig  # noqa: E402
from services.common.testing import RunningServer, serve_in_thread  # noqa: E402
from trisystem import vocabulary  # noqa: E402
from trisystem.codec import chunk_from_proto  # noqa: E402
from trisystem.observation import RobotObservation  # noqa: E402
from trisystem.progress import TAU_SUCC  # noqa: E402
from trisystem.v1 import (  # noqa: E402
    brain_pb2,
    brain_pb2_grpc,
    cerebellum_pb2,
    cerebellum_pb2_grpc,
    common_pb2,
    critic_pb2,
    critic_pb2_grpc,
)

VOCAB = vocabulary.load()
LARGE_BOWL, SMALL_BOWL = VOCAB.subtasks[0].text, VOCAB.subtasks[1].text


@pytest.fixture(scope="module")
def cerebellum() -> Iterator[RunningServer]:
    with serve_in_thread("cerebellum", "scripted") as srv:
        yield srv


def act(srv: RunningServer, obs: RobotObservation, subtask: str, **kw: int) -> common_pb2.ActionChunk:
    req = cerebellum_pb2.ActRequest(observation=wire(obs, seq=kw.pop("seq", 1)), subtask=subtask, **kw)
    return cerebellum_pb2_grpc.CerebellumStub(channel(srv)).Act(req, timeout=10)


def test_scripted_card(cerebellum: RunningServer) -> None:
    card = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Describe(common_pb2.DescribeRequest(), timeout=5)
    assert (card.backend, card.horizon, card.reads_privileged, card.action_dim) == ("scripted", 50, True, 14)


def test_chunk_is_h_joint_targets_within_limits(env: TablewareEnv, cerebellum: RunningServer) -> None:
    obs = env.reset("scattered", 3)
    chunk = act(cerebellum, obs, LARGE_BOWL, epoch=4, seq=9)
    actions = chunk_from_proto(chunk)
    assert actions.shape == (50, 14) and actions.dtype == np.float32 and np.isfinite(actions).all()
    assert (actions >= env.spec.lower - 1e-6).all() and (actions <= env.spec.upper + 1e-6).all()
    assert (chunk.epoch, chunk.observation_seq, chunk.subtask) == (4, 9, LARGE_BOWL)
    assert chunk.dt == pytest.approx(0.05) and 0 < chunk.model_seconds < 5
    assert chunk_from_proto(act(cerebellum, obs, LARGE_BOWL, horizon=7)).shape == (7, 14)


def test_single_system_baseline_sends_the_instruction(env: TablewareEnv, cerebellum: RunningServer) -> None:
    obs = env.reset("ordered", 0)
    chunk = act(cerebellum, obs, VOCAB.instruction)
    assert chunk_from_proto(chunk).shape == (50, 14) and chunk.subtask == VOCAB.instruction


def test_scripted_needs_the_privileged_block(env: TablewareEnv, cerebellum: RunningServer) -> None:
    msg = wire(env.reset("ordered", 0))
    msg.ClearField("privileged")
    with pytest.raises(grpc.RpcError) as err:
        cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act(
            cerebellum_pb2.ActRequest(observation=msg, subtask=LARGE_BOWL), timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "no privileged block" in err.value.details()


def test_horizon_option() -> None:
    with serve_in_thread("cerebellum", "scripted", {"horizon": "20"}) as srv:
        card = cerebellum_pb2_grpc.CerebellumStub(channel(srv)).Describe(common_pb2.DescribeRequest(), timeout=5)
    assert card.horizon == 20
    with pytest.raises(ValueError, match="horizon=0: must be in 1"), \
            serve_in_thread("cerebellum", "scripted", {"horizon": "0"}):
        pass
    with pytest.raises(ValueError, match="horizon='many': expected an integer"), \
            serve_in_thread("cerebellum", "scripted", {"horizon": "many"}):
        pass


def test_three_servers_complete_a_subtask_on_the_twin(env: TablewareEnv, cerebellum: RunningServer) -> None:
    """Act -> execute the chunk -> Evaluate, until the oracle Critic's V passes tau_succ; then the oracle Brain,
    told "<g> completed", names the next subtask."""
    obs = env.reset("ordered", 0)
    values = []
    with serve_in_thread("critic", "oracle") as critic, serve_in_thread("brain", "oracle") as brain:
        evaluate = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate
        for k in range(12):
            for action in chunk_from_proto(act(cerebellum, obs, LARGE_BOWL, seq=k)):
                env.step(action)
            obs = env.observe()
            verdict = evaluate(critic_pb2.EvaluateRequest(observation=wire(obs, k), subtask=LARGE_BOWL),
                               timeout=5).verdict
            assert verdict.kind == critic_pb2.Verdict.PROGRESS
            values.append(verdict.value)
            if verdict.value > TAU_SUCC:
                break
        assert values[-1] > TAU_SUCC, f"large bowl not placed after {len(values)} chunks: V = {values}"
        assert values == sorted(values), f"progress should rise while the expert works: {values}"
        req = brain_pb2.PlanRequest(observation=wire(obs), instruction=VOCAB.instruction,
                                    memory=VOCAB.completed(LARGE_BOWL))
        assert brain_pb2_grpc.BrainStub(channel(brain)).Plan(req, timeout=5).subtask == SMALL_BOWL


@pytest.mark.slow
def test_fallen_episode_through_the_three_servers(cerebellum: RunningServer) -> None:
    """A real push knocks a cup over: the oracle Critic answers <aci>, the oracle Brain (told "accident happened")
    names the recovery subtask, the scripted Cerebellum rights the cup, and the task ends in success."""
    env = TablewareEnv(TwinConfig(render=False))
    obs = env.reset("fallen", 0)
    memory, subtasks, anomalies = "", [], 0
    try:
        with serve_in_thread("critic", "oracle") as critic, serve_in_thread("brain", "oracle") as brain:
            plan = brain_pb2_grpc.BrainStub(channel(brain)).Plan
            evaluate = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate
            for _ in range(12):
                subtask = plan(brain_pb2.PlanRequest(observation=wire(obs), instruction=VOCAB.instruction,
                                                     memory=memory), timeout=5).subtask
                subtasks.append(subtask)
                if subtask == VOCAB.terminal:
                    break
                memory = VOCAB.memory_stagnation
                for _ in range(40):  # chunks of 10 steps, a critic verdict after each
                    for action in chunk_from_proto(act(cerebellum, obs, subtask, horizon=10)):
                        env.step(action)
                    obs = env.observe()
                    verdict = evaluate(critic_pb2.EvaluateRequest(observation=wire(obs), subtask=subtask),
                                       timeout=5).verdict
                    if verdict.kind == critic_pb2.Verdict.ANOMALY:
                        memory, anomalies = VOCAB.memory_accident, anomalies + 1
                        break
                    if verdict.value > TAU_SUCC:
                        memory = VOCAB.completed(subtask)
                        break
    finally:
        env.close()
    assert env.push_started_at is not None and anomalies >= 1
    assert VOCAB.subtasks[3].text in subtasks, subtasks
    assert subtasks[-1] == VOCAB.terminal and obs.privileged is not None and obs.privileged.task_success, subtasks
