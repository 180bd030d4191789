"""The full pipeline with the committed retrieval model on freshly recorded twin episodes (slow: it records them)."""

import numpy as np
import pytest

from annotation.cli import DEFAULT_MODEL
from annotation.dual_encoder import DualEncoderRetrieval
from annotation.evaluate import score_episode
from annotation.pipeline import annotate_states, video_sampler
from robot_agent.twin.cli import collect
from robot_agent.twin.recording import LeRobotDataset
from trisystem import vocabulary

pytestmark = pytest.mark.slow


def test_pipeline_beats_kinematics_alone_on_recorded_episodes(tmp_path):
    v = vocabulary.load()
    texts = [s.text for s in v.subtasks]
    collect(tmp_path / "ds", ("ordered", "scattered"), episodes=1, seed_start=900, progress=False)
    ds = LeRobotDataset(tmp_path / "ds")
    backend = DualEncoderRetrieval(DEFAULT_MODEL)
    for ep in ds:
        truth = [v.base_of(x).text if x and x != v.terminal else "" for x in ep.subtask()]
        ann = annotate_states(ep.state, video_sampler(ep, ds.cameras), backend, texts)
        score = score_episode(ep.index, ann, truth, noisy=False)
        # kinematics alone over-segments; retrieval merges most of its false positives away
        assert score.pipeline_precision > score.kinematic_precision
        assert len(ann.segments) < len(ann.starts)
        assert score.frame_accuracy > 0.6, score
        assert set(np.unique(ann.frame_labels)) <= set(texts)
