"""A recording killed mid-episode leaves a dataset that opens, with the partial episode dropped and said so.

The recorder is a real process (this file run as a script) writing synthetic episodes with ``DatasetWriter``; the
test kills it with SIGKILL in the middle of an episode.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from trisystem.dataset import pack, recording
from trisystem.dataset.columns import DatasetConfig
from trisystem.dataset.reader import LeRobotDataset, open_dataset
from trisystem.dataset.recording import InterruptedRecordingWarning
from trisystem.dataset.writer import DatasetWriter

CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
SIZE = 64
LENGTHS = (12, 9, 400)  # the last one is killed part way


def _frame(t: int, cam: int) -> np.ndarray:
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.stack([(x + 3 * t) % 256, (y + 40 * cam) % 256, np.full_like(x, 60 + 20 * cam)], axis=-1)
    return img.astype(np.uint8)


def _episode(index: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(index)
    return rng.standard_normal((length, 14)).astype(np.float32), rng.standard_normal((length, 14)).astype(np.float32)


def _config() -> DatasetConfig:
    return DatasetConfig(image_size=SIZE)


def record(root: Path, lengths: tuple[int, ...]) -> None:
    """The recorder: episodes of ``lengths`` frames, printing each frame it wrote ("<episode> <frame>")."""
    with DatasetWriter(root, _config(), append=(root / "meta" / "info.json").exists()) as w:
        for length in lengths:
            index = w.begin_episode()
            state, action = _episode(index, length)
            for i in range(length):
                w.add_frame(state[i], action[i], {c: _frame(i, k) for k, c in enumerate(CAMS)})
                print(index, i, flush=True)
            w.end_episode(seed=index)


def _kill_during(root: Path, episode: int, frame: int) -> None:
    """Run the recorder and SIGKILL it once it wrote ``frame`` of ``episode``."""
    proc = subprocess.Popen([sys.executable, __file__, str(root), *map(str, LENGTHS)], stdout=subprocess.PIPE,
                            text=True)
    try:
        for line in proc.stdout:
            if line.split() == [str(episode), str(frame)]:
                proc.send_signal(signal.SIGKILL)
                break
        else:
            pytest.fail(f"the recorder ended before frame {frame} of episode {episode} (exit {proc.wait()})")
    finally:
        proc.kill()
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL


def _assert_intact(ds: LeRobotDataset, index: int, length: int) -> None:
    ep = ds.episode(index)
    state, action = _episode(index, length)
    assert ep.length == length and np.array_equal(ep.state, state) and np.array_equal(ep.action, action)
    for k, cam in enumerate(CAMS):
        video = ep.video(cam)
        expected = np.stack([_frame(i, k) for i in range(length)])
        assert video.shape == expected.shape
        assert np.abs(video.astype(np.int16) - expected).mean() < 3.0


def test_a_recorder_killed_mid_episode_leaves_a_dataset_that_opens_without_it(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _kill_during(root, episode=2, frame=20)
    with pytest.warns(InterruptedRecordingWarning, match="episode 2 .* stopped before the episode ended"):
        union = open_dataset(root)
    ds = union.parts[0]
    assert union.num_episodes == 2 and ds.info["total_episodes"] == 2
    assert union.interrupted[root].episode_index == 2 and ds.interrupted.episode_index == 2
    for index in (0, 1):
        _assert_intact(ds, index, LENGTHS[index])
    assert pack.unreferenced_files(root, ds.episodes, _config())  # the partial episode's video files

    # The next writer deletes what the dead one left, says so, and appends after the whole episodes.
    with pytest.warns(InterruptedRecordingWarning, match="deleted 3 files of it"):
        record(root, (5, 7))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = LeRobotDataset(root)
    assert ds.num_episodes == 4 and ds.interrupted is None
    for index, length in enumerate((*LENGTHS[:2], 5, 7)):
        _assert_intact(ds, index, length)
    assert [e["data/file_index"] for e in ds.episodes] == [0, 1, 2, 2]  # the new two packed in one file
    assert not pack.unreferenced_files(root, ds.episodes, _config())


def test_a_recorder_killed_in_its_first_episode_leaves_no_dataset_and_a_clean_start(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _kill_during(root, episode=0, frame=3)
    with pytest.raises(FileNotFoundError, match="the recording of episode 0 .* stopped before the episode ended"):
        LeRobotDataset(root)
    with pytest.warns(InterruptedRecordingWarning, match="episode 0"):
        record(root, (6,))
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 1 and ds.interrupted is None
    _assert_intact(ds, 0, 6)
    assert sorted(p.relative_to(root).parts[0] for p in root.rglob("*") if p.is_file()) == [
        "data", "meta", "meta", "meta", "meta", "videos", "videos", "videos"]


def test_a_second_writer_is_refused_while_one_records(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, _config()) as w:
        w.begin_episode()
        with pytest.raises(RuntimeError, match="being recorded by another writer"):
            DatasetWriter(root, _config(), append=True)
        w.discard_episode()
    assert not root.exists() or not any(root.rglob("*.mp4"))


@pytest.mark.slow
def test_a_twin_collection_killed_mid_episode_resumes_to_a_whole_dataset(tmp_path: Path) -> None:
    pytest.importorskip("robot_agent.twin.env", reason="the twin is not built yet")
    out = tmp_path / "ds"
    argv = [sys.executable, "-m", "trisystem.cli", "twin", "collect", "--scenario", "ordered", "--episodes", "3",
            "--max-steps", "30", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while (rec := recording.current(out)) is None or rec.episode_index < 1:  # the second episode has begun
            assert proc.poll() is None and time.monotonic() < deadline, "the collection never began episode 1"
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        proc.kill()
        proc.wait(10)
    with pytest.warns(InterruptedRecordingWarning):
        ds = LeRobotDataset(out)
    assert ds.interrupted is not None and ds.interrupted.episode_index == ds.num_episodes >= 1
    for ep in ds:
        assert ep.length == 30 and ep.state.shape == (30, 14)
        assert all(ep.video(cam).shape == (30, 224, 224, 3) for cam in ds.cameras)
    resumed = subprocess.run([*argv, "--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "stopped before the episode ended" in resumed.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = LeRobotDataset(out)
    assert sorted(e["seed"] for e in ds.episodes) == [0, 1, 2] and ds.interrupted is None
    assert not pack.unreferenced_files(out, ds.episodes, DatasetConfig())


if __name__ == "__main__":
    record(Path(sys.argv[1]), tuple(int(n) for n in sys.argv[2:]))
