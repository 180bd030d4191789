"""The twin retrieval model and the pipeline on a constructed episode (real FK of the twin's arms)."""

import numpy as np
import pytest
import torch

from annotation.dual_encoder import DualEncoderConfig, DualEncoderRetrieval, preprocess, train
from annotation.pipeline import PipelineConfig, annotate_states, sample_frames
from robot_agent.twin import scene
from trisystem.views import CAMERAS

TEXTS = ["pick and place the large bowl", "pick and place the small bowl"]
COLORS = [(200, 40, 40), (40, 40, 200)]


def _views(k: int, rng) -> dict[str, np.ndarray]:
    img = np.full((224, 224, 3), COLORS[k], np.uint8)
    img = np.clip(img + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    return {c: img for c in CAMERAS}


def _samples(n: int, rng) -> tuple[torch.Tensor, list[str]]:
    images = torch.stack([preprocess(_views(i % 2, rng), DualEncoderConfig()) for i in range(n)])
    return images, [TEXTS[i % 2] for i in range(n)]


@pytest.fixture(scope="module")
def retrieval(tmp_path_factory):
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    images, labels = _samples(96, rng)
    out = tmp_path_factory.mktemp("retrieval")
    metrics = train(images, labels, TEXTS, out, DualEncoderConfig(epochs=4))
    assert metrics["val_accuracy"] == 1.0
    return DualEncoderRetrieval(out)


def test_retrieval_ranks_the_right_string(retrieval):
    rng = np.random.default_rng(1)
    assert retrieval.retrieve([_views(0, rng), _views(1, rng)], TEXTS) == TEXTS
    assert retrieval.score([_views(0, rng)], TEXTS + ["right the fallen cup"]).shape == (1, 3)


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="dual_encoder.pt"):
        DualEncoderRetrieval(tmp_path)


def test_validation_holds_out_whole_episodes(tmp_path):
    rng = np.random.default_rng(2)
    images, labels = _samples(40, rng)
    groups = [i // 10 for i in range(40)]
    metrics = train(images, labels, TEXTS, tmp_path, DualEncoderConfig(epochs=1), val_fraction=0.25, groups=groups)
    assert metrics["val_split"] == "episodes"
    with pytest.raises(ValueError, match="group ids"):
        train(images, labels, TEXTS, tmp_path, DualEncoderConfig(epochs=1), groups=groups[:5])
    with pytest.raises(ValueError, match="40 images but 39 labels"):
        train(images, labels[:39], TEXTS, tmp_path, DualEncoderConfig(epochs=1))


def test_sample_frames_stay_inside_intervals():
    picks = sample_frames([0, 40, 41], 100, 3)
    assert all(40 > i >= 0 for i in picks[0]) and picks[1] == [40] and all(41 <= i < 100 for i in picks[2])


def test_pipeline_merges_a_spurious_keyframe(retrieval):
    """Two subtasks by the left arm with a hesitation in the first: kinematics proposes extra keyframes, and
    retrieval merges them, leaving the one true boundary (at frame 150)."""
    n = 300
    home = scene.HOME.copy()
    states = np.tile(home, (n, 1))
    t = np.arange(n)
    # waist sweeps out and back per subtask, with a pause (hesitation) inside the first
    states[:, 0] = np.where(t < 150, 0.6 * np.sin(np.pi * np.clip(t - np.where(t > 70, 40, 0), 0, 110) / 110),
                            -0.6 * np.sin(np.pi * (t - 150) / 150))
    states[:, 6] = np.where((t % 150 > 50) & (t % 150 < 110), 0.0, 1.0)
    truth = [TEXTS[0]] * 150 + [TEXTS[1]] * 150
    rng = np.random.default_rng(2)

    def frames_at(indices):
        return [_views(0 if i < 150 else 1, rng) for i in indices]

    ann = annotate_states(states, frames_at, retrieval, TEXTS, PipelineConfig())
    assert len(ann.starts) > 2  # kinematics alone over-segments
    assert [s.label for s in ann.segments] == TEXTS
    assert abs(ann.segments[1].start - 150) <= 15
    assert sum(a == b for a, b in zip(ann.frame_labels, truth, strict=True)) / n > 0.9
