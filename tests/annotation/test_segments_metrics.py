"""Label merging, per-frame conversion and the segmentation metrics."""

import pytest

from annotation.metrics import boundaries, boundary_f1, edit_score, frame_accuracy
from annotation.segments import Segment, from_frames, merge_labels, to_frames


def test_identical_consecutive_labels_merge():
    segs = merge_labels([0, 30, 70, 120], ["a", "a", "b", "b"], 150)
    assert segs == [Segment(0, 70, "a"), Segment(70, 150, "b")]


def test_merge_rejects_bad_keyframes():
    with pytest.raises(ValueError, match="frame 0"):
        merge_labels([5, 10], ["a", "b"], 20)
    with pytest.raises(ValueError, match="increase"):
        merge_labels([0, 10, 10], ["a", "b", "c"], 20)
    with pytest.raises(ValueError, match="labels"):
        merge_labels([0, 10], ["a"], 20)


def test_frames_round_trip():
    segs = [Segment(0, 3, "a"), Segment(3, 5, "b")]
    labels = to_frames(segs, 5)
    assert labels == ["a", "a", "a", "b", "b"]
    assert from_frames(labels) == segs


def test_boundary_f1_matches_within_tolerance_one_to_one():
    s = boundary_f1([100, 110, 300], [105, 250], tolerance=15)
    assert s.true_positives == 1 and s.precision == pytest.approx(1 / 3) and s.recall == pytest.approx(0.5)
    assert boundary_f1([], []).f1 == 1.0
    assert boundary_f1([10], []).f1 == 0.0


def test_frame_accuracy_and_edit_score():
    assert frame_accuracy(["a", "a", "b"], ["a", "b", "b"]) == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        frame_accuracy(["a"], ["a", "b"])
    a = [Segment(0, 5, "x"), Segment(5, 9, "y")]
    assert edit_score(a, a) == 1.0
    assert edit_score([Segment(0, 9, "x")], a) == pytest.approx(0.5)
    assert boundaries(a) == [5]
