"""Datasets recorded before the dataset moved to ``trisystem.dataset`` still open and train.

``tests/fixtures/dataset_v3_premove`` was written by the pre-move recorder (``robot_agent/twin/recording.py`` at
commit 1f09134): the Critic tests' synthetic episodes (3 episodes, 240 frames, 32² frames, one accident) with
``subtask_auto`` labels written back. A twin recording made now must have the same layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from tests.critic.conftest import PLAN, synthetic_frames
from trisystem import cli, vocabulary
from trisystem.dataset.reader import LeRobotDataset

PREMOVE = Path(__file__).resolve().parents[1] / "fixtures" / "dataset_v3_premove"


def test_a_premove_dataset_opens_with_its_labels_and_frames() -> None:
    ds = LeRobotDataset(PREMOVE)
    assert ds.num_episodes == 3 and ds.info["total_frames"] == 240
    vocab = vocabulary.load()
    for i in range(3):
        ep = ds.episode(i)
        assert list(ep.subtask("auto")) == list(ep.subtask("gt"))
        assert ep.anomaly.any() == (i == 1)
    frames = ds.episode(0).video("cam_high")
    assert frames.shape == (sum(n for _, n in PLAN), 32, 32, 3)
    first = synthetic_frames(0, 0, PLAN[0][1], False)["cam_high"]
    assert np.abs(frames[0].astype(int) - first.astype(int)).mean() < 8  # lossy video, same picture
    assert ds.episode(2).subtask()[0] == vocab.subtasks[0].text


def test_the_twin_records_the_premove_layout(tmp_path: Path) -> None:
    out = tmp_path / "twin"
    assert cli.main(["twin", "collect", "--scenario", "ordered", "--episodes", "1", "--max-steps", "10",
                     "--out", str(out), "--no-progress"]) == 0
    old = json.loads((PREMOVE / "meta" / "info.json").read_text())
    new = json.loads((out / "meta" / "info.json").read_text())
    for key in ("codebase_version", "data_path", "video_path", "chunks_size", "fps", "robot_type"):
        assert new[key] == old[key], key
    written_back = {"subtask_auto", "subtask_index_auto"}
    assert set(new["features"]) == set(old["features"]) - written_back
    for name, feature in new["features"].items():
        assert feature["dtype"] == old["features"][name]["dtype"], name
    old_ep, new_ep = LeRobotDataset(PREMOVE).episodes[0], LeRobotDataset(out).episodes[0]
    lerobot_columns = {k for k in old_ep if not k.startswith("stats/") and k not in ("scenario", "seed", "success")}
    assert lerobot_columns <= set(new_ep)


def test_a_premove_dataset_trains_the_critic(tmp_path: Path) -> None:
    data = tmp_path / "premove"
    shutil.copytree(PREMOVE, data)  # training writes nothing into a dataset, but the fixture stays untouched
    out = tmp_path / "critic"
    assert cli.main(["critic", "train", "--recipe", "tiny", "--data", str(data), "--out", str(out), "--source",
                     "auto", "--view-size", "32", "--epochs", "1", "--batch-size", "16", "--frame-stride", "4",
                     "--val-fraction", "0.34", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_frames"] > 0 and metrics["final"]["epoch"] == 1
    assert json.loads((out / "critic.json").read_text())["source"] == "auto"
