"""Datasets recorded before the dataset moved to ``trisystem.dataset`` still open and train.

``tests/fixtures/dataset_v3_premove`` holds what the pre-move recorder (``robot_agent/twin/recording.py`` at
commit 1f09134) wrote of the Critic tests' synthetic episodes (3 episodes, 240 frames, 32² frames, one accident),
with ``subtask_auto`` labels written back: its parquet files and metadata, which are what the move touched. Its
videos are not kept in git: the ``premove`` fixture encodes the same deterministic frames into the files and frame
ranges that the pre-move metadata names (video encoding, ``trisystem.video``, did not move). A twin recording made
now must have the same layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from robot_agent.twin.env import ENVIRONMENT_NAMES
from tests.critic.conftest import ACCIDENT_AT, ACCIDENT_END, PLAN, synthetic_frames
from trisystem import cli, vocabulary
from trisystem.dataset.columns import ENVIRONMENT_KEY
from trisystem.dataset.reader import LeRobotDataset
from trisystem.video import Mp4Writer, pick_video_codec

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "dataset_v3_premove"
ANOMALOUS = (1,)  # the episode whose first attempt at subtask 1 ends in an accident (as the fixture was written)


def _episode_frames(e: int) -> list[dict[str, np.ndarray]]:
    """The frames of episode ``e`` in the order ``write_synthetic`` recorded them."""
    out = []
    for g, length in PLAN:
        if e in ANOMALOUS and g == 1:
            out += [synthetic_frames(g, k, length, k >= ACCIDENT_AT) for k in range(ACCIDENT_END)]
        out += [synthetic_frames(g, k, length, False) for k in range(length)]
    return out


@pytest.fixture(scope="module")
def premove(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture with its videos encoded where, and over the frame ranges, its pre-move metadata says."""
    root = tmp_path_factory.mktemp("premove") / "ds"
    shutil.copytree(FIXTURE, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    frames = [f for e in range(3) for f in _episode_frames(e)]
    for key, feature in info["features"].items():
        if feature["dtype"] != "video":
            continue
        path = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        writer = Mp4Writer(path, info["fps"], 32, 32, codec=pick_video_codec(), gop=20)
        try:
            for f in frames:
                writer.write(f[key.removeprefix("observation.images.")])
        finally:
            writer.close()
    return root


def test_a_premove_dataset_opens_with_its_labels_and_frames(premove: Path) -> None:
    ds = LeRobotDataset(premove)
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
    old = json.loads((FIXTURE / "meta" / "info.json").read_text())
    new = json.loads((out / "meta" / "info.json").read_text())
    for key in ("codebase_version", "data_path", "video_path", "chunks_size", "fps", "robot_type"):
        assert new[key] == old[key], key
    written_back = {"subtask_auto", "subtask_index_auto"}
    assert set(new["features"]) == set(old["features"]) - written_back | {ENVIRONMENT_KEY}  # new: object poses
    assert new["features"][ENVIRONMENT_KEY]["names"] == list(ENVIRONMENT_NAMES)
    for name, feature in new["features"].items():
        if name == ENVIRONMENT_KEY:
            continue
        assert feature["dtype"] == old["features"][name]["dtype"], name
    old_ep, new_ep = LeRobotDataset(FIXTURE).episodes[0], LeRobotDataset(out).episodes[0]
    lerobot_columns = {k for k in old_ep if not k.startswith("stats/") and k not in ("scenario", "seed", "success")}
    assert lerobot_columns <= set(new_ep)


def test_a_premove_dataset_trains_the_critic(premove: Path, tmp_path: Path) -> None:
    data = premove
    out = tmp_path / "critic"
    assert cli.main(["critic", "train", "--recipe", "tiny", "--data", str(data), "--out", str(out), "--source",
                     "auto", "--view-size", "32", "--epochs", "1", "--batch-size", "16", "--frame-stride", "4",
                     "--val-fraction", "0.34", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_frames"] > 0 and metrics["final"]["epoch"] == 1
    assert json.loads((out / "critic.json").read_text())["source"] == "auto"
