"""A small synthetic recorded dataset (written with the twin's real LeRobot writer) whose frames encode progress:
cam_high shows a bar growing with the subtask's progress, its colour names the subtask; an accident paints a red
block from its onset on. The Critic pipeline must learn it; the twin itself is not needed for these tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from trisystem import vocabulary

SIZE = 32
PLAN = [(0, 30), (1, 24), (2, 20)]  # (subtask index in vocabulary.subtasks, length)


def synthetic_frames(subtask: int, k: int, length: int, accident: bool) -> dict[str, np.ndarray]:
    """The three camera frames of frame k of a segment."""
    high = np.full((SIZE, SIZE, 3), 40, np.uint8)
    w = int(round(SIZE * (k + 1) / length))
    high[8:16, :w] = (60 + 60 * subtask, 200, 255 - 60 * subtask)
    if accident:
        high[20:30, 20:30] = (255, 0, 0)
    left = np.full((SIZE, SIZE, 3), 90 + 3 * k % 100, np.uint8)
    right = np.full((SIZE, SIZE, 3), 30 * subtask, np.uint8)
    return {"cam_high": high, "cam_left_wrist": left, "cam_right_wrist": right}


ACCIDENT_AT, ACCIDENT_END = 12, 18  # an anomalous first attempt at subtask 1: accident at frame 12, ends at 18


def write_synthetic(root: Path, episodes: int = 4, anomalous: tuple[int, ...] = (1,)) -> Path:
    """Record ``episodes`` synthetic episodes the way the twin labels them: in those listed in ``anomalous`` the first
    attempt at subtask 1 ends in an accident (every frame of that attempt flagged), then a clean retry follows."""
    from trisystem.dataset.columns import DatasetConfig
    from trisystem.dataset.writer import DatasetWriter

    vocab = vocabulary.load()
    with DatasetWriter(root, DatasetConfig(image_size=SIZE)) as w:
        for e in range(episodes):
            w.begin_episode()
            for g, length in PLAN:
                text = vocab.subtasks[g].text
                if e in anomalous and g == 1:
                    for k in range(ACCIDENT_END):
                        w.add_frame(np.zeros(14, np.float32), np.zeros(14, np.float32),
                                    synthetic_frames(g, k, length, k >= ACCIDENT_AT), subtask=text, anomaly=True,
                                    fault="drop" if k >= ACCIDENT_AT else "")
                for k in range(length):
                    w.add_frame(np.zeros(14, np.float32), np.zeros(14, np.float32),
                                synthetic_frames(g, k, length, False), subtask=text)
            w.end_episode(scenario="synthetic", seed=e, success=True)
    return root


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("critic_data") / "ds")
