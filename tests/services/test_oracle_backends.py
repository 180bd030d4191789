"""The twin's oracle Brain and oracle Critic on loopback, fed real twin observations (rendered frames included)."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import grpc  # noqa: E402
import mujoco  # noqa: E402
import pytest  # noqa: E402
from service_doubles import channel, wire  # noqa: E402

from robot_agent.twin.env import TablewareEnv  # noqa: E402
from services.common.testing import RunningServer, serve_in_thread  # noqa: E402
from trisystem import vocabulary  # noqa: E402
from trisystem.observation import RobotObservation  # noqa: E402
from trisystem.progress import ANOMALY_TOKEN, TAU_SUCC  # noqa: E402
from trisystem.v1 import brain_pb2, brain_pb2_grpc, common_pb2, critic_pb2, critic_pb2_grpc  # noqa: E402

VOCAB = vocabulary.load()
LARGE_BOWL, SMALL_BOWL, CUP, RECOVERY = (s.text for s in VOCAB.subtasks)


@pytest.fixture(scope="module")
def brain() -> Iterator[RunningServer]:
    with serve_in_thread("brain", "oracle") as srv:
        yield srv


@pytest.fixture(scope="module")
def critic() -> Iterator[RunningServer]:
    with serve_in_thread("critic", "oracle") as srv:
        yield srv


def settle(env: TablewareEnv, steps: int = 10) -> RobotObservation:
    hold = env.state()
    for _ in range(steps):
        env.step(hold)
    return env.observe()


def put_large_bowl_on_plate(env: TablewareEnv) -> RobotObservation:
    plate = env.object_pose("plate")
    a = env._obj_qpos["large_bowl"]
    env.data.qpos[a:a + 3] = (plate[0], plate[1], plate[2] + 0.012)
    mujoco.mj_forward(env.model, env.data)
    return settle(env)


def knock_over(env: TablewareEnv, cup: str = "cup_a") -> RobotObservation:
    a = env._obj_qpos[cup]
    env.data.qpos[a + 2] += 0.03
    env.data.qpos[a + 3:a + 7] = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)
    mujoco.mj_forward(env.model, env.data)
    return settle(env)


def plan(srv: RunningServer, obs: RobotObservation, memory: str = "") -> str:
    req = brain_pb2.PlanRequest(observation=wire(obs), instruction=VOCAB.instruction, memory=memory)
    return brain_pb2_grpc.BrainStub(channel(srv)).Plan(req, timeout=5).subtask


def evaluate(srv: RunningServer, obs: RobotObservation, subtask: str) -> critic_pb2.EvaluateResponse:
    req = critic_pb2.EvaluateRequest(observation=wire(obs), subtask=subtask)
    return critic_pb2_grpc.CriticStub(channel(srv)).Evaluate(req, timeout=5)


def test_oracle_cards_say_they_read_privileged_truth(brain: RunningServer, critic: RunningServer) -> None:
    card = brain_pb2_grpc.BrainStub(channel(brain)).Describe(common_pb2.DescribeRequest(), timeout=5)
    assert (card.backend, card.reads_privileged, card.task) == ("oracle", True, "arrange_tableware")
    assert list(card.cameras) == []  # an oracle reads no frames
    card = critic_pb2_grpc.CriticStub(channel(critic)).Describe(common_pb2.DescribeRequest(), timeout=5)
    assert (card.backend, card.reads_privileged, card.bins) == ("oracle", True, 101)


def test_oracle_episode_states(env: TablewareEnv, brain: RunningServer, critic: RunningServer) -> None:
    obs = env.reset("ordered", 0)
    assert set(obs.images) == {"cam_high", "cam_left_wrist", "cam_right_wrist"}
    assert plan(brain, obs) == LARGE_BOWL
    start = evaluate(critic, obs, LARGE_BOWL)
    assert start.verdict.kind == critic_pb2.Verdict.PROGRESS
    assert start.verdict.value == pytest.approx(start.verdict.bin / 100 - 1)
    assert start.verdict.text == str(start.verdict.bin) and start.verdict.value < TAU_SUCC
    assert start.model_seconds > 0

    obs = put_large_bowl_on_plate(env)  # the subtask succeeded, the gripper is open at home: V > tau_succ
    assert plan(brain, obs, VOCAB.completed(LARGE_BOWL)) == SMALL_BOWL
    done = evaluate(critic, obs, LARGE_BOWL).verdict
    assert done.kind == critic_pb2.Verdict.PROGRESS and done.value > TAU_SUCC and done.bin >= 96
    assert evaluate(critic, obs, SMALL_BOWL).verdict.value < TAU_SUCC

    obs = knock_over(env)  # a fallen cup: <aci> for every subtask but the recovery one
    assert plan(brain, obs, VOCAB.memory_accident) == RECOVERY
    for subtask in (SMALL_BOWL, CUP):
        verdict = evaluate(critic, obs, subtask).verdict
        assert (verdict.kind, verdict.text) == (critic_pb2.Verdict.ANOMALY, ANOMALY_TOKEN)
    recovery = evaluate(critic, obs, RECOVERY).verdict
    assert recovery.kind == critic_pb2.Verdict.PROGRESS and recovery.value < TAU_SUCC


def test_oracle_brain_arm_explicit(env: TablewareEnv) -> None:
    obs = env.reset("ordered", 1)
    with serve_in_thread("brain", "oracle", {"arm_explicit": "true"}) as srv:
        subtask = plan(srv, obs)
    assert VOCAB.get(subtask).arm in ("left", "right")
    assert VOCAB.base_of(subtask).text == LARGE_BOWL


def test_oracles_need_the_privileged_block(env: TablewareEnv, brain: RunningServer, critic: RunningServer) -> None:
    obs = env.reset("ordered", 0)
    msg = wire(obs)
    msg.ClearField("privileged")
    with pytest.raises(grpc.RpcError) as err:
        brain_pb2_grpc.BrainStub(channel(brain)).Plan(
            brain_pb2.PlanRequest(observation=msg, instruction=VOCAB.instruction), timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "no privileged block" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        critic_pb2_grpc.CriticStub(channel(critic)).Evaluate(
            critic_pb2.EvaluateRequest(observation=msg, subtask=LARGE_BOWL), timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "no privileged block" in err.value.details()


def test_oracle_brain_rejects_another_instruction(env: TablewareEnv, brain: RunningServer) -> None:
    req = brain_pb2.PlanRequest(observation=wire(env.reset("ordered", 0)), instruction="make coffee")
    with pytest.raises(grpc.RpcError) as err:
        brain_pb2_grpc.BrainStub(channel(brain)).Plan(req, timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "'make coffee'" in err.value.details()


def test_oracle_backend_options_are_checked() -> None:
    with pytest.raises(ValueError, match="no option"), serve_in_thread("critic", "oracle", {"colour": "red"}):
        pass
    with pytest.raises(ValueError, match="expected true or false"), \
            serve_in_thread("brain", "oracle", {"arm_explicit": "maybe"}):
        pass


def test_oracles_accept_observations_without_frames(env: TablewareEnv, brain: RunningServer,
                                                     critic: RunningServer) -> None:
    obs = env.reset("ordered", 0)
    obs.images.clear()
    assert plan(brain, obs) == LARGE_BOWL
    assert evaluate(critic, obs, LARGE_BOWL).verdict.kind == critic_pb2.Verdict.PROGRESS
