"""The flow Cerebellum: trained on a recorded dataset, served (batched), blind to privileged truth."""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
from pathlib import Path

import grpc
import numpy as np
import pyarrow.parquet as pq
import pytest

from robot_agent.twin.env import ENVIRONMENT_NAMES
from services.cerebellum.backend import BACKENDS, ActInput
from services.cerebellum.flow import policy as P
from services.cerebellum.flow.config import FlowConfig, FlowTrainConfig
from services.cerebellum.flow.data import FAULTY, build_samples, frame_prompts
from services.cerebellum.flow.processor import GRIPPERS, Normalizer, relative_mask
from services.cerebellum.flow.train import TrainArgs
from services.cerebellum.server import request_seed
from services.common.backend import load_backend
from services.common.testing import serve_in_thread
from trisystem import vocabulary
from trisystem.codec import chunk_from_proto, observation_to_proto
from trisystem.dataset.columns import ENVIRONMENT_KEY, INFO_PATH
from trisystem.dataset.reader import LeRobotDataset, open_dataset
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation
from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc, common_pb2
from trisystem.views import CAMERAS

VOCAB = vocabulary.load()
G = VOCAB.subtasks[0].text


def _obs(seed: int = 0, truth: PrivilegedTruth | None = None) -> RobotObservation:
    rng = np.random.default_rng(seed)
    return RobotObservation(images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMERAS},
                            state=rng.normal(0, 0.1, 14).astype(np.float32), privileged=truth)


def test_training_writes_a_checkpoint_metrics_and_the_trajectory_plot(checkpoint: Path) -> None:
    metrics = json.loads((checkpoint / "metrics.json").read_text())
    assert metrics["train_samples"] > 0 and metrics["final"]["epoch"] == 1
    val = metrics["final"]["val"]
    assert {"first_step_mae", "chunk_mae", "flow_loss"} <= set(val)
    assert set(val["by_prompt"]) <= set(metrics["train_samples_by_prompt"]) and val["by_prompt"]
    assert sum(p["samples"] for p in val["by_prompt"].values()) == min(metrics["val_samples"], TrainArgs.max_val)
    assert (checkpoint / "trajectories.png").stat().st_size > 1000
    # the pose head (--pose-loss): every object of the recording's environment state, placed within the table's
    # size (an untrained head would be near the mean, an unnormalized one metres off)
    assert set(val["pose_error_cm_by_object"]) == {n.rsplit(".", 1)[0] for n in ENVIRONMENT_NAMES}
    assert 0 < val["pose_error_cm"] < 60
    meta = json.loads((checkpoint / "flow.json").read_text())
    assert meta["config"]["pose_dim"] == len(ENVIRONMENT_NAMES) and meta["config"]["train"]["pose_loss"] == 0.5
    assert meta["config"]["pose_condition"] and meta["config"]["relative_arms"]
    assert meta["val_episodes"] and set(meta["normalizer"]) == {"state_mean", "state_std", "action_mean",
                                                                 "action_std"}


def test_samples_leave_out_faulty_frames_and_timed_out_attempts_and_follow_the_phrasing(demonstrations: Path
                                                                                         ) -> None:
    kept_any = faulty_any = False
    for ep in LeRobotDataset(demonstrations):
        plain = frame_prompts(ep, FlowConfig(train=FlowTrainConfig(source="gt")))
        kept = plain != ""
        kept_any |= bool(kept.any())
        faulty = np.isin(ep.fault, sorted(FAULTY)) | ep.anomaly
        faulty_any |= bool(faulty.any())
        assert not (kept & faulty).any()
        m = ep.meta
        for start, end, outcome in zip(m["segments/start"], m["segments/end"], m["segments/outcome"], strict=True):
            if outcome == "timeout":  # the small bowl, cut by the recording's end
                assert not kept[start:end].any()
        single = frame_prompts(ep, FlowConfig(train=FlowTrainConfig(source="gt", phrasing="instruction")))
        assert set(single[single != ""]) <= {VOCAB.instruction} and (single != "").sum() == kept.sum()
        explicit = frame_prompts(ep, FlowConfig(train=FlowTrainConfig(source="gt", phrasing="arm_explicit")))
        assert all(VOCAB.get(p).arm for p in explicit[explicit != ""])
        no_left = frame_prompts(ep, FlowConfig(train=FlowTrainConfig(source="gt", left_arm_bowls=False)))
        m = ep.meta
        for start, end, arm, text in zip(m["segments/start"], m["segments/end"], m["segments/arm"],
                                         m["segments/subtask"], strict=True):
            if arm == "left" and "bowl" in text:
                assert not (no_left[start:end] != "").any()
    assert kept_any and faulty_any


def test_the_pose_loss_needs_recorded_poses(demonstrations: Path, tmp_path: Path) -> None:
    """A recording made before the environment state was recorded: the trainer says what is missing."""
    plain = tmp_path / "plain"
    shutil.copytree(demonstrations, plain)
    for path in LeRobotDataset(plain).data_files():
        pq.write_table(pq.read_table(path).drop_columns([ENVIRONMENT_KEY]), path)
    info = json.loads((plain / INFO_PATH).read_text())
    del info["features"][ENVIRONMENT_KEY]
    (plain / INFO_PATH).write_text(json.dumps(info))
    config = FlowConfig(horizon=10, train=FlowTrainConfig(source="gt", pose_loss=1.0))
    with pytest.raises(ValueError, match="no observation.environment_state column; record the data again"):
        build_samples(open_dataset(plain), [0, 1], config, tmp_path / "cache", progress=False)


def test_the_policy_reads_no_privileged_truth(checkpoint: Path) -> None:
    """The same cameras and state give the same chunk with no privileged block, and with one whose poses lie."""
    backend = load_backend(BACKENDS, "flow", {"checkpoint": str(checkpoint)})
    backend.load()
    assert backend.card().reads_privileged is False
    lie = PrivilegedTruth("ordered", (ObjectPose("cup_a", (9.0, 9.0, 9.0), (1.0, 0.0, 0.0, 0.0)),),
                          fallen_objects=("cup_a",), task_success=True)
    chunks = [backend.act_batch([ActInput(_obs(0, truth), G, 10, seed=5)])[0] for truth in (None, lie)]
    np.testing.assert_array_equal(chunks[0], chunks[1])
    other = backend.act_batch([ActInput(_obs(0), G, 10, seed=6)])[0]
    assert not np.array_equal(chunks[0], other)  # the seed is the noise: a different request samples anew


def _request(obs: RobotObservation, subtask: str, epoch: int, robot: str = "r0") -> cerebellum_pb2.ActRequest:
    req = cerebellum_pb2.ActRequest(subtask=subtask, epoch=epoch)
    observation_to_proto(obs, robot_id=robot, seq=epoch, capture_time=0.0, out=req.observation)
    return req


def test_arm_actions_relative_or_absolute_decode_to_the_demonstrated_chunk() -> None:
    rng = np.random.default_rng(0)
    states, chunks = rng.normal(0, 0.5, (8, 14)).astype(np.float32), rng.normal(0, 0.5, (8, 5, 14)).astype(np.float32)
    moved = states + 0.1
    for arms in (True, False):
        norm = Normalizer.fit(states, chunks, relative_mask(14, arms))
        np.testing.assert_allclose(norm.actions(norm.target(chunks, states), states), chunks, atol=1e-5)
        # relative: the same targets from a moved state move the chunk with it; absolute: they stay where they lead
        shifted = norm.actions(norm.target(chunks, states), moved) - chunks
        arm = [j for j in range(14) if j not in GRIPPERS]
        np.testing.assert_allclose(shifted[..., arm], 0.1 if arms else 0.0, atol=1e-5)
        np.testing.assert_allclose(shifted[..., list(GRIPPERS)], 0.0, atol=1e-5)
    raw = FlowConfig().to_json()
    del raw["relative_arms"]  # a checkpoint written before the switch took the arms relative
    assert FlowConfig.from_json(raw).relative_arms


def test_pose_condition_needs_the_pose_loss() -> None:
    with pytest.raises(ValueError, match="pose_condition"):
        FlowConfig(pose_condition=True)
    assert FlowConfig(pose_condition=True, train=FlowTrainConfig(pose_loss=1.0)).pose_condition


def test_the_caller_seeds_the_noise_when_it_sets_sample_seed() -> None:
    a, b = _request(_obs(0), G, epoch=3, robot="r0"), _request(_obs(0), G, epoch=9, robot="r1")
    assert request_seed(a) != request_seed(b)  # the server's own seed: robot, epoch and observation
    a.sample_seed = b.sample_seed = 12345  # the simulated clock's: the episode and the tick, whatever the robot
    assert request_seed(a) == request_seed(b) == 12345


def test_served_and_batched_across_concurrent_requests(checkpoint: Path) -> None:
    with serve_in_thread("cerebellum", "flow", {"checkpoint": str(checkpoint)}) as srv:
        channel = grpc.insecure_channel(srv.address, options=[("grpc.max_send_message_length", 1 << 24)])
        stub = cerebellum_pb2_grpc.CerebellumStub(channel)
        card = stub.Describe(common_pb2.DescribeRequest(), timeout=5)
        assert (card.backend, card.horizon, card.reads_privileged) == ("flow", 10, False)
        results: dict[int, object] = {}

        def call(k: int) -> None:
            try:
                subtask = G if k != 3 else "fly to the moon"
                results[k] = stub.Act(_request(_obs(k), subtask, epoch=k + 1, robot=f"r{k}"), timeout=30)
            except grpc.RpcError as e:
                results[k] = e

        threads = [threading.Thread(target=call, args=(k,)) for k in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        bad = results.pop(3)
        assert isinstance(bad, grpc.RpcError) and bad.code() == grpc.StatusCode.INVALID_ARGUMENT
        for k, chunk in results.items():
            assert chunk_from_proto(chunk).shape == (10, 14) and chunk.epoch == k + 1
        assert max(srv.server.servicer.batch_sizes) > 1  # concurrent calls shared a forward pass
        with pytest.raises(grpc.RpcError) as too_long:
            req = _request(_obs(0), G, epoch=1)
            req.horizon = 11
            stub.Act(req, timeout=10)
        assert too_long.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "at most 10" in too_long.value.details()
        channel.close()


def test_an_exported_checkpoint_predicts_the_same_within_half_precision(checkpoint: Path, tmp_path: Path) -> None:
    from trisystem import cli

    out = tmp_path / "shipped"
    assert cli.main(["cerebellum", "export", "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    a, b = P.load(checkpoint), P.load(out)
    obs = _obs(1)
    tiles = a.config.views.tile(obs.images)[None]
    import torch

    noise = torch.zeros((1, 10 * 14))
    np.testing.assert_allclose(a.predict(tiles, obs.state[None], [G], noise),
                               b.predict(tiles, obs.state[None], [G], noise), atol=2e-2)
    assert (out / "model.safetensors").stat().st_size < (checkpoint / "model.safetensors").stat().st_size


def test_a_served_policy_drives_the_first_frames_then_the_expert_takes_over(checkpoint: Path, tmp_path: Path) -> None:
    """``twin collect --takeover``: the policy, asked over gRPC, drives the first attempt's first frames (labelled
    ``policy``); the expert continues the same attempt; no training sample starts on them or reaches into them."""
    from trisystem import cli

    out = tmp_path / "ds"
    with serve_in_thread("cerebellum", "flow", {"checkpoint": str(checkpoint)}) as srv:
        assert cli.main(["twin", "collect", "--scenario", "ordered", "--episodes", "1", "--max-steps", "40",
                         "--out", str(out), "--no-progress", "--takeover", srv.address, "--takeover-rate", "1",
                         "--takeover-frames", "12", "12"]) == 0
        assert len(srv.server.servicer.batch_sizes) == 2  # 12 frames at 10 actions per chunk
    ep = next(iter(LeRobotDataset(out)))
    fault = np.asarray(ep.fault, dtype=str)
    assert (fault[:12] == "policy").all() and (fault[12:] != "policy").all()
    assert ep.meta["segments/fault"][0] == "policy" and ep.meta["segments/end"][0] > 12  # the expert took over
    config = FlowConfig(horizon=10, train=FlowTrainConfig(source="gt"))
    assert not (frame_prompts(ep, config) != "").any()  # 40 frames: the attempt timed out, none is a sample
    # as if the expert had completed the attempt in those 40 frames: the frames it drove are samples
    ep = dataclasses.replace(ep, meta={**ep.meta, "segments/outcome": ["completed"]})
    kept = frame_prompts(ep, config) != ""
    assert not kept[:12].any() and kept[12:].all()
    # driven frames later on: the 9 frames before them would have chunks of 10 reaching into them
    later = np.full(ep.length, "", dtype=object)
    later[30:35] = "policy"
    columns = {**ep.columns, "fault_gt": later, "anomaly_gt": np.zeros(ep.length, dtype=bool)}
    kept = frame_prompts(dataclasses.replace(ep, columns=columns), config) != ""
    assert kept[:21].all() and not kept[21:35].any() and kept[35:].all()
    # parked arms (twin collect --park) the same
    later[30:35] = "park"
    kept = frame_prompts(dataclasses.replace(ep, columns=columns), config) != ""
    assert kept[:21].all() and not kept[21:35].any() and kept[35:].all()


def test_a_takeover_server_that_is_down_is_named(tmp_path: Path) -> None:
    from trisystem import cli
    from trisystem.launcher import free_ports

    address = f"127.0.0.1:{free_ports(1)[0]}"
    with pytest.raises(RuntimeError, match=f"takeover Cerebellum at {address}"):
        cli.main(["twin", "collect", "--scenario", "ordered", "--episodes", "1", "--max-steps", "20",
                  "--out", str(tmp_path / "ds"), "--no-progress", "--takeover", address, "--takeover-rate", "1",
                  "--takeover-frames", "5", "5"])
