"""The full pipeline with the committed retrieval model on freshly recorded twin episodes (slow: it records them),
seeds the model never saw (training used 100-116 and 600-616)."""

import numpy as np
import pytest

from annotation.cli import DEFAULT_MODEL
from annotation.dual_encoder import DualEncoderRetrieval
from annotation.evaluate import score_episode
from annotation.pipeline import annotate_states, video_sampler
from robot_agent.twin.cli import collect
from trisystem import vocabulary
from trisystem.dataset.reader import LeRobotDataset

pytestmark = pytest.mark.slow


def test_pipeline_matches_truth_within_tolerance_on_recorded_episodes(tmp_path):
    v = vocabulary.load()
    texts = [s.text for s in v.subtasks]
    collect(tmp_path / "ds", ("ordered", "scattered", "left_cup"), episodes=1, seed_start=900, progress=False)
    ds = LeRobotDataset(tmp_path / "ds")
    backend = DualEncoderRetrieval(DEFAULT_MODEL)
    for ep in ds:
        truth = [v.base_of(x).text if x and x != v.terminal else "" for x in ep.subtask()]
        ann = annotate_states(ep.state, video_sampler(ep, ds.cameras), backend, texts)
        score = score_episode(ep.index, ann, truth, noisy=False, tolerance=15)
        # the subtasks in the true order, every boundary within ±15 frames, and kinematics alone over-segments
        assert score.edit == 1.0 and score.pipeline_f1 == 1.0, score
        assert score.frame_accuracy >= 0.95, score
        assert score.kinematic_precision < score.pipeline_precision
        assert set(np.unique(ann.frame_labels)) <= set(texts)
