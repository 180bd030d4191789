"""train -> eval -> calibrate through the CLI on a synthetic recorded dataset, then the florence2 backend answers."""

import json

import numpy as np
import pytest

from services.common.backend import load_backend
from services.critic.backend import BACKENDS
from tests.critic.conftest import synthetic_frames
from trisystem import cli, vocabulary
from trisystem.observation import RobotObservation
from trisystem.verdict import Verdict


@pytest.fixture(scope="module")
def checkpoint(synthetic_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("critic_ckpt") / "tiny"
    rc = cli.main(["critic", "train", "--recipe", "tiny", "--data", str(synthetic_dataset), "--out", str(out),
                   "--view-size", "32", "--epochs", "1", "--batch-size", "16", "--frame-stride", "3",
                   "--other-stride", "6", "--val-fraction", "0.25", "--quiet"])
    assert rc == 0
    return out


def test_train_writes_checkpoint_and_metrics(checkpoint):
    for name in ("model.safetensors", "config.json", "tokenizer.json", "critic.json", "metrics.json",
                 "train_state.pt"):
        assert (checkpoint / name).exists(), name
    metrics = json.loads((checkpoint / "metrics.json").read_text())
    assert [e["epoch"] for e in metrics["epochs"]] == [1]
    assert "val" in metrics["final"] and "voc" in metrics["final"]["val"]
    assert "other_false_completion_rate" in metrics["final"]["val"]  # --other-stride: other subtasks asked too
    meta = json.loads((checkpoint / "critic.json").read_text())
    assert set(meta["lmax"]) == {s.text for s in vocabulary.load().subtasks[:3]}


def test_resume_continues_from_the_last_epoch(checkpoint, synthetic_dataset):
    rc = cli.main(["critic", "train", "--recipe", "tiny", "--data", str(synthetic_dataset), "--out",
                   str(checkpoint), "--view-size", "32", "--epochs", "2", "--batch-size", "16", "--frame-stride",
                   "3", "--other-stride", "6", "--val-fraction", "0.25", "--resume", "--quiet"])
    assert rc == 0
    epochs = json.loads((checkpoint / "metrics.json").read_text())["epochs"]
    assert [e["epoch"] for e in epochs] == [1, 2]


def test_eval_and_calibrate(checkpoint, synthetic_dataset, tmp_path):
    out = tmp_path / "eval.json"
    assert cli.main(["critic", "eval", "--checkpoint", str(checkpoint), "--data", str(synthetic_dataset),
                     "--json", str(out), "--latency-calls", "20", "--quiet"]) == 0
    res = json.loads(out.read_text())
    for key in ("voc", "value_mae", "aci_recall", "false_alarms_per_episode", "completion", "latency", "goals"):
        assert key in res
    assert res["other_subtask"]["questions"] > 0  # asked about subtasks that are not running, too
    assert res["aci_onsets"] == 1 and res["episodes"] == 4
    assert res["latency"]["p50_ms"] > 0 and res["latency"]["threads"] == 1
    assert (tmp_path / "eval.png").stat().st_size > 1000
    assert cli.main(["critic", "calibrate", "--checkpoint", str(checkpoint), "--data", str(synthetic_dataset),
                     "--quiet"]) == 0
    cal = json.loads((checkpoint / "calibration.json").read_text())
    assert cal["default"] == {"tau_succ": -0.041, "n_stag": 180}
    assert cal["aci_threshold"] in [c["threshold"] for c in cal["aci_candidates"]]
    for c in cal["subtasks"].values():
        assert -0.31 < c["tau_succ"] < 0 and c["n_stag_proposed"] >= 20


def test_florence2_backend_answers(checkpoint):
    backend = load_backend(BACKENDS, "florence2", {"checkpoint": str(checkpoint)})
    backend.load()
    backend.warmup()
    card = backend.card()
    assert card.backend == "florence2" and len(card.checkpoint_sha256) == 64 and card.bins == 101
    obs = RobotObservation(images=synthetic_frames(0, 5, 30, accident=False), state=np.zeros(14, np.float32))
    v = backend.evaluate(obs, vocabulary.load().subtasks[0].text)
    assert isinstance(v, Verdict) and v.kind in ("progress", "anomaly", "no_verdict")
    with pytest.raises(ValueError, match="not in the"):
        backend.evaluate(obs, "juggle the plates")
    with pytest.raises(ValueError, match="lack camera"):
        backend.evaluate(RobotObservation(images={}, state=np.zeros(14, np.float32)), "pick and place the cup")


def test_florence2_server_answers_evaluate_on_loopback(checkpoint):
    import grpc

    from services.common.testing import serve_in_thread
    from trisystem.codec import observation_to_proto
    from trisystem.v1 import critic_pb2, critic_pb2_grpc

    obs = RobotObservation(images=synthetic_frames(1, 20, 24, accident=False), state=np.zeros(14, np.float32))
    with serve_in_thread("critic", "florence2", {"checkpoint": str(checkpoint), "image_size": "32"},
                         metrics=False) as srv, grpc.insecure_channel(srv.address) as ch:
        stub = critic_pb2_grpc.CriticStub(ch)
        req = critic_pb2.EvaluateRequest(observation=observation_to_proto(obs, robot_id="t", seq=1, capture_time=0.0),
                                         subtask=vocabulary.load().subtasks[1].text)
        res = stub.Evaluate(req, timeout=10)
        assert res.verdict.kind in (critic_pb2.Verdict.PROGRESS, critic_pb2.Verdict.ANOMALY,
                                    critic_pb2.Verdict.NO_VERDICT)
        assert res.verdict.text
        from trisystem.v1 import common_pb2

        card = stub.Describe(common_pb2.DescribeRequest(), timeout=10)
        assert card.backend == "florence2" and card.bins == 101


def test_export_halves_the_checkpoint(checkpoint, tmp_path):
    from services.critic.learned import model as M

    assert cli.main(["critic", "export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "x")]) == 0
    size = (tmp_path / "x" / "model.safetensors").stat().st_size
    assert size < 0.6 * (checkpoint / "model.safetensors").stat().st_size
    assert not (tmp_path / "x" / "train_state.pt").exists()
    critic = M.load(tmp_path / "x")
    assert next(critic.model.parameters()).dtype.is_floating_point
    assert str(next(critic.model.parameters()).dtype) == "torch.float32"
