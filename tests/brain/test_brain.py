"""The learned Brain: trained on a recorded dataset, evaluated, served; constrained to its vocabulary; blind to
privileged truth."""

from __future__ import annotations

import json
from pathlib import Path

import grpc
import numpy as np
import pytest

from services.brain.backend import BACKENDS
from services.brain.learned import model as M
from services.brain.learned.data import attempts, build_samples, episode_moments, runs
from services.brain.learned.decoding import DecodeConfig, plan
from services.common.backend import NoAnswer, load_backend
from services.common.learned.tiles import episode_tiles
from services.common.testing import serve_in_thread
from trisystem import cli, vocabulary
from trisystem.codec import observation_to_proto
from trisystem.dataset.reader import Episode, LeRobotDataset, open_dataset
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation
from trisystem.v1 import brain_pb2, brain_pb2_grpc
from trisystem.views import CAMERAS

VOCAB = vocabulary.load()


@pytest.fixture(scope="module")
def brain_checkpoint(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("brain") / "tiny"
    assert cli.main(["brain", "train", "--data", str(recorded), "--out", str(out), "--source", "gt",
                     "--view-size", "32", "--epochs", "1", "--batch-size", "16", "--val-fraction", "0.34",
                     "--threads", "1", "--quiet"]) == 0
    return out


def _obs(seed: int = 0, truth: PrivilegedTruth | None = None) -> RobotObservation:
    rng = np.random.default_rng(seed)
    return RobotObservation(images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMERAS},
                            state=np.zeros(14, np.float32), privileged=truth)


def test_decision_moments_follow_the_segments(recorded: Path) -> None:
    ep = LeRobotDataset(recorded).episode(1)
    cfg = M.BrainTrainConfig(source="gt", window=2)
    moments = episode_moments(ep, 1, cfg, np.random.default_rng(0))
    segs = runs([str(x) for x in ep.subtask("gt")], VOCAB.terminal)
    assert moments[0].kind == "start" and moments[0].memory == "" and moments[0].target == segs[0][2]
    for m in moments:
        assert m.target in M.answers(False)
        if m.kind == "completed":
            assert m.memory.endswith(" completed")
        if m.kind == "stagnation":
            assert m.memory == VOCAB.memory_stagnation
        if m.kind in ("start", "completed"):
            assert m.offset is not None and abs(m.offset) <= cfg.window
    completed = [m for m in moments if m.kind == "completed"]
    assert completed and {m.frame - m.offset for m in completed if m.offset is not None} <= {e for _, e, _ in segs}


def test_an_accident_followed_by_a_retry_is_a_moment_of_its_own() -> None:
    """A missed grasp and its retry carry the same label: the accident's end still splits them, so the Brain learns
    that "accident happened" can mean "try it again", not only "right the fallen cup"."""
    bowl, cup = VOCAB.subtasks[1].text, VOCAB.subtasks[2].text
    labels = [bowl] * 30 + [cup] * 20
    assert runs(labels, VOCAB.terminal) == [(0, 30, bowl), (30, 50, cup)]
    # the first bowl attempt ended in an accident at frame 12, then the bowl again
    assert attempts(labels, [12], VOCAB.terminal, window=2) == [
        (0, 12, bowl, True), (12, 30, bowl, False), (30, 50, cup, False)]
    # an accident ending a frame before the labels' boundary, or a frame after it: that boundary is its moment
    for end in (29, 31):
        assert attempts(labels, [end], VOCAB.terminal, window=2) == [(0, 30, bowl, True), (30, 50, cup, False)]


def test_automatic_labels_that_outlast_an_accident_make_no_retry() -> None:
    """On automatic labels the twin's accidents are aligned with the labels' boundaries first. The labels here name
    the small bowl 10 frames after the twin's large-bowl attempt ended in an accident: read as recorded, that is a
    retry of the large bowl 10 frames long, answered "large bowl completed" -> small bowl."""
    large, small = VOCAB.subtasks[0].text, VOCAB.subtasks[1].text
    auto = np.array([large] * 60 + [small] * 80, dtype=object)
    anomaly = np.zeros(140, bool)
    anomaly[:50] = True
    ep = Episode(dataset=None, index=0, columns={"anomaly_gt": anomaly, "subtask_auto": auto},  # type: ignore[arg-type]
                 meta={"length": 140, "segments/start": [0, 50], "segments/end": [50, 140],
                       "segments/outcome": ["anomaly", "completed"]})
    moments = episode_moments(ep, 0, M.BrainTrainConfig(source="auto", window=2), np.random.default_rng(0))
    assert {(m.kind, m.target) for m in moments if 40 <= m.frame <= 70 and m.kind != "alarm"} == {("accident", small)}
    # from the twin's end of the accident (frame 50) on, not only around the labels' switch (60)
    assert {m.frame for m in moments if m.kind == "accident"} == {48, 50, 52, 54, 56, *range(58, 63)}
    # the twin's accident end as recorded: a 10-frame retry of the large bowl, then "large bowl completed"
    assert attempts(list(auto), [50], VOCAB.terminal, window=2) == [
        (0, 50, large, True), (50, 60, large, False), (60, 140, small, False)]


def test_a_false_alarm_is_answered_by_the_running_subtask() -> None:
    """The Critic's false <aci> asks the Brain "accident happened" in the middle of a clean attempt: the answer is
    the subtask still running, which the scene shows undone."""
    large, small = VOCAB.subtasks[0].text, VOCAB.subtasks[1].text
    gt = np.array([large] * 60 + [small] * 80, dtype=object)
    ep = Episode(dataset=None, index=0, columns={"anomaly_gt": np.zeros(140, bool), "subtask_gt": gt},  # type: ignore[arg-type]
                 meta={"length": 140})
    moments = episode_moments(ep, 0, M.BrainTrainConfig(source="gt", window=2, alarms_per_segment=3),
                              np.random.default_rng(0))
    alarms = [m for m in moments if m.kind == "alarm"]
    assert len(alarms) == 6 and all(m.memory == VOCAB.memory_accident for m in alarms)
    assert all(m.target == (large if 2 <= m.frame < 58 else small) for m in alarms)
    assert all(62 <= m.frame < 138 for m in alarms if m.target == small)


def test_parked_arms_are_stagnation_moments_of_the_subtask_after_them() -> None:
    """Frames the twin recorded with both arms parked after a completion (``twin collect --park``) are asked
    "stagnation timeout" and answered by the subtask the labels name after the park, whatever they say during it."""
    large, small = VOCAB.subtasks[0].text, VOCAB.subtasks[1].text
    auto = np.array([large] * 70 + [small] * 70, dtype=object)  # the labels switch 10 frames into the park
    fault = np.array([""] * 140, dtype=object)
    fault[60:80] = "park"
    ep = Episode(dataset=None, index=0,  # type: ignore[arg-type]
                 columns={"anomaly_gt": np.zeros(140, bool), "subtask_auto": auto, "fault_gt": fault},
                 meta={"length": 140})
    cfg = M.BrainTrainConfig(source="auto", window=2, stagnation_per_segment=0, park_stride=4)
    parked = [m for m in episode_moments(ep, 0, cfg, np.random.default_rng(0)) if m.kind == "stagnation"]
    assert [(m.frame, m.target, m.memory) for m in parked] == [
        (f, small, VOCAB.memory_stagnation) for f in range(60, 80, 4)]
    off = M.BrainTrainConfig(source="auto", window=2, stagnation_per_segment=0, park_stride=0)
    assert not [m for m in episode_moments(ep, 0, off, np.random.default_rng(0)) if m.kind == "stagnation"]


def test_a_cup_left_lying_until_the_completion_is_righted_after_it() -> None:
    """Late righting (``twin collect --late-right``): a cup pushed over at frame 30 lies while the large bowl goes on
    to its completion. That completion is answered by righting the cup, and no stagnation or alarm sample is drawn
    while it lies (either answer would do there: now or at the completion)."""
    large, right = VOCAB.subtasks[0].text, next(s.text for s in VOCAB.subtasks if s.recovery)
    gt = np.array([large] * 60 + [right] * 40, dtype=object)
    fault = np.array([""] * 100, dtype=object)
    fault[30:60] = "push"
    ep = Episode(dataset=None, index=0,  # type: ignore[arg-type]
                 columns={"anomaly_gt": np.zeros(100, bool), "subtask_gt": gt, "fault_gt": fault},
                 meta={"length": 100, "segments/start": [0, 60], "segments/end": [60, 100],
                       "segments/outcome": ["completed", "completed"]})
    cfg = M.BrainTrainConfig(source="gt", window=2, stagnation_per_segment=20, alarms_per_segment=20)
    moments = episode_moments(ep, 0, cfg, np.random.default_rng(0))
    done = [m for m in moments if m.kind == "completed" and m.memory == VOCAB.completed(large)]
    assert {m.frame for m in done} == set(range(58, 63)) and {m.target for m in done} == {right}
    inside = [m for m in moments if m.kind in ("stagnation", "alarm") and m.target == large]
    assert inside and all(m.frame < 30 for m in inside)


def test_samples_of_a_later_part_show_that_parts_frames(recorded: Path, tmp_path: Path) -> None:
    """Trainers read several datasets as one: a moment of the second part must carry the union's episode index,
    so its image is that episode's frame (Episode.index counts within the part and named the first part's)."""
    other = tmp_path / "other"
    assert cli.main(["twin", "collect", "--scenario", "scattered", "--episodes", "1", "--seed-start", "7",
                     "--max-steps", "30", "--out", str(other), "--no-progress"]) == 0
    union = open_dataset([recorded, other])
    first = LeRobotDataset(recorded).num_episodes
    cfg = M.BrainTrainConfig(source="gt", window=1)
    s = build_samples(union, [first], cfg, M.TINY, tmp_path / "cache", progress=False)
    assert {m.episode for m in s.moments} == {first}
    frames = list(episode_tiles(LeRobotDataset(other), 0, M.TINY))
    for i, m in enumerate(s.moments):
        assert np.array_equal(s.tiles[np.array([i])][0], frames[m.frame])


def test_train_and_eval_write_their_figures(brain_checkpoint: Path, recorded: Path, tmp_path: Path) -> None:
    metrics = json.loads((brain_checkpoint / "metrics.json").read_text())
    assert metrics["train_samples"] > 0 and "accuracy" in metrics["final"]["val"]
    out = tmp_path / "eval.json"
    assert cli.main(["brain", "eval", "--checkpoint", str(brain_checkpoint), "--data", str(recorded), "--json",
                     str(out), "--latency-calls", "16", "--quiet"]) == 0
    res = json.loads(out.read_text())
    assert set(res["confusion"]) == set(M.answers(False)) and res["samples"] > 0
    assert sum(sum(r.values()) for r in res["confusion"].values()) == res["samples"]
    completed = res["by_offset"]["completed"]
    assert sum(c["samples"] for c in completed.values()) == res["by_kind"]["completed"]["samples"]
    assert res["latency"]["threads"] == 1 and (tmp_path / "eval.png").stat().st_size > 1000


def test_constrained_decoding_refuses_what_the_vocabulary_does_not_hold(brain_checkpoint: Path) -> None:
    """Answers are always vocabulary strings; asked to be sure beyond what the model gives, it refuses and names
    the answer it preferred."""
    brain = M.load(brain_checkpoint)
    tile = brain.recipe.tile(_obs(3).images)[None]
    free = plan(brain, tile, [VOCAB.instruction], [""], DecodeConfig(min_prob=0.0, min_mass=0.0))[0]
    assert free.subtask in M.answers(False)
    refused = plan(brain, tile, [VOCAB.instruction], [""], DecodeConfig(min_prob=0.0, min_mass=1.0))[0]
    assert refused.subtask is None and refused.preferred in M.answers(False) and refused.mass < 1.0
    backend = load_backend(BACKENDS, "florence2", {"checkpoint": str(brain_checkpoint), "min_prob": "1.0"})
    backend.load()
    with pytest.raises(NoAnswer, match="no_plan: the Brain preferred"):
        backend.plan(_obs(3), VOCAB.instruction, "")


def test_served_and_blind_to_privileged_truth(brain_checkpoint: Path) -> None:
    lie = PrivilegedTruth("ordered", (ObjectPose("cup_a", (9.0, 9.0, 9.0), (1.0, 0.0, 0.0, 0.0)),),
                          completed_subtasks=tuple(s.text for s in VOCAB.subtasks), task_success=True)
    backend = load_backend(BACKENDS, "florence2", {"checkpoint": str(brain_checkpoint), "min_prob": "0"})
    backend.load()
    assert backend.card().reads_privileged is False

    def outcome(truth: PrivilegedTruth | None) -> str:  # the plan, or the refusal naming what it preferred
        try:
            return backend.plan(_obs(1, truth), VOCAB.instruction, VOCAB.completed(VOCAB.subtasks[0].text))
        except NoAnswer as e:
            return str(e)

    assert outcome(None) == outcome(lie)
    with serve_in_thread("brain", "florence2", {"checkpoint": str(brain_checkpoint), "min_prob": "1.0"}) as srv:
        stub = brain_pb2_grpc.BrainStub(grpc.insecure_channel(
            srv.address, options=[("grpc.max_send_message_length", 1 << 24)]))
        req = brain_pb2.PlanRequest(instruction=VOCAB.instruction)
        observation_to_proto(_obs(2), robot_id="r0", seq=1, capture_time=0.0, out=req.observation)
        with pytest.raises(grpc.RpcError) as refused:
            stub.Plan(req, timeout=20)
        assert refused.value.code() == grpc.StatusCode.ABORTED and "no_plan" in refused.value.details()
