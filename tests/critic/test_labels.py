"""Label formula against hand-computed cases (paper §3.3)."""

import numpy as np
import pytest

from services.critic.learned.labels import (
    LabelConfig,
    Segment,
    aci_frames,
    find_segments,
    lmax_per_subtask,
    other_subtask_values,
    segment_labels,
    segment_values,
    target_value,
)
from trisystem.dataset.reader import Episode
from trisystem.progress import bin_to_value, value_to_bin


def test_segment_of_lmax_length_runs_from_minus_one_to_zero():
    v = segment_values(10, 10.0)
    assert v[-1] == 0.0  # end of the segment: completion
    assert v[0] == pytest.approx(-0.9)  # t = 1 of 10: (1 - 10) / 10
    v = segment_values(11, 10.0)
    assert v[0] == -1.0  # start -1 once L >= L_max + 1
    assert np.all(np.diff(v) > 0)


def test_short_segment_starts_above_minus_one():
    v = segment_values(5, 10.0)
    assert v.tolist() == pytest.approx([-0.4, -0.3, -0.2, -0.1, 0.0])


def test_long_segment_is_clipped_at_minus_one():
    v = segment_values(30, 10.0)
    assert v[:20].tolist() == [-1.0] * 20  # (t - 30) / 10 < -1 for t < 20
    assert v[20] == pytest.approx(-0.9)
    assert v[-1] == 0.0


def test_p90_rule_uses_non_anomalous_lengths():
    segs = [Segment(0, "a", 0, n) for n in range(1, 11)]  # lengths 1..10: p90 = 9.1 (linear interpolation)
    segs.append(Segment(0, "a", 0, 500, onset=480))  # an accident does not stretch L_max
    segs.append(Segment(0, "b", 0, 7, onset=0))  # only anomalous segments: their lengths are used
    lmax = lmax_per_subtask(segs)
    assert lmax["a"] == pytest.approx(9.1)
    assert lmax["b"] == pytest.approx(7.0)
    assert lmax_per_subtask(segs, LabelConfig(percentile=50))["a"] == pytest.approx(5.5)


def test_segments_split_on_subtask_and_anomaly_flag():
    labels = ["a"] * 5 + [""] * 2 + ["b"] * 30 + ["b"] * 4
    flags = [False] * 7 + [True] * 30 + [False] * 4
    segs = find_segments(labels, flags, episode=3)
    assert segs == [Segment(3, "a", 0, 5), Segment(3, "b", 7, 37, onset=17), Segment(3, "b", 37, 41)]


def test_aci_window_is_the_final_frames_or_starts_at_a_known_accident():
    seg = find_segments(["g"] * 30, [True] * 30)[0]
    assert seg.onset == 10 and not seg.onset_recorded  # moment unknown: the final 20 frames
    assert list(aci_frames(seg, 30)) == list(range(10, 30))
    short = find_segments(["g"] * 8, [True] * 8, config=LabelConfig(aci_window=20))[0]
    assert short.onset == 0 and list(aci_frames(short, 8)) == list(range(8))
    assert find_segments(["g"] * 30, [True] * 30, config=LabelConfig(aci_window=5))[0].onset == 25
    pushed = find_segments(["g"] * 30 + ["h"] * 40, [True] * 30 + [False] * 40, accidents=[27, 50])[0]
    assert pushed.onset == 27 and pushed.onset_recorded  # a recorded accident inside the attempt pins the onset
    assert list(aci_frames(pushed, 70)) == list(range(27, 47))  # reaching past the segment's end
    assert list(aci_frames(pushed, 35)) == list(range(27, 35))
    assert find_segments(["g"] * 30, [True] * 30, accidents=[0])[0].onset == 10  # at the start: no moment


def test_segment_labels_bins_and_aci():
    lmax = {"g": 10.0}
    normal = segment_labels(Segment(0, "g", 100, 111), lmax)
    assert [fl.text for fl in normal] == [str(b) for b in [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100]]
    assert [fl.frame for fl in normal] == list(range(100, 111))
    anomalous = segment_labels(Segment(0, "g", 0, 30, onset=10), lmax)
    assert [fl.frame for fl in anomalous] == list(range(10, 30))  # frames before the window carry no target
    assert [fl.frame for fl in segment_labels(Segment(0, "g", 0, 30, onset=25), lmax, episode_length=100)] == list(
        range(25, 45))
    assert all(fl.text == "<aci>" and fl.anomaly for fl in anomalous)
    with pytest.raises(KeyError, match="no L_max"):
        segment_labels(Segment(0, "h", 0, 3), lmax)


def test_bin_mapping_and_inverse():
    for b in range(101):
        assert value_to_bin(bin_to_value(b)) == b
        assert target_value(str(b)) == pytest.approx(b / 100 - 1)
    assert value_to_bin(-0.041) == 96
    assert target_value("<aci>") is None
    with pytest.raises(ValueError):
        target_value("seven")


def test_bad_inputs():
    with pytest.raises(ValueError, match="anomaly flags"):
        find_segments(["a", "a"], [False])
    with pytest.raises(ValueError):
        segment_values(0, 10.0)
    with pytest.raises(ValueError):
        LabelConfig(aci_window=0)


def test_recorded_attempt_boundaries_split_two_accidents_in_a_row():
    labels, flags = ["g"] * 50 + ["g"] * 10, [True] * 50 + [False] * 10
    assert len(find_segments(labels, flags)) == 2
    segs = find_segments(labels, flags, boundaries=[0, 30, 50])
    assert segs == [Segment(0, "g", 0, 30, onset=10), Segment(0, "g", 30, 50, onset=30), Segment(0, "g", 50, 60)]


def test_other_subtask_values_count_to_the_next_completion():
    # A runs 0-10, B 10-20 (accident), B again 20-30, C 30-40 times out (not completed)
    a, b1, b2, c = (Segment(0, "A", 0, 10), Segment(0, "B", 10, 20, onset=15),
                    Segment(0, "B", 20, 30), Segment(0, "C", 30, 40))
    segs, done = [a, b1, b2, c], [a, b2]
    vb = other_subtask_values(segs, done, "B", 45, lmax=20.0)
    assert vb[0] == -1.0 and vb[9] == pytest.approx((9 - 29) / 20)  # B completes on frame 29: 20 frames to go
    assert np.isnan(vb[10:30]).all()  # B's own frames are not "other"
    assert (vb[30:40] == 0.0).all()  # done and never tried again
    assert np.isnan(vb[40:]).all()  # no segment there
    va = other_subtask_values(segs, done, "A", 45, lmax=20.0)
    assert (va[10:40] == 0.0).all()
    assert np.isnan(other_subtask_values(segs, done, "C", 45, lmax=20.0)).all()  # never completed: unknown
    # completed once, then attempted again without completing: unknown after the new attempt began
    retry = [Segment(0, "A", 0, 10), Segment(0, "B", 10, 20), Segment(0, "A", 20, 30)]
    v = other_subtask_values(retry, retry[:2], "A", 30, lmax=20.0)
    assert np.isnan(v[10:20]).all()
    with pytest.raises(ValueError, match="L_max"):
        other_subtask_values(segs, done, "B", 45, lmax=0.0)


def test_automatic_labels_that_lag_an_accident_leave_no_false_completion():
    """The twin flags its small-bowl attempt 0-20 (a push); automatic labels name righting the cup from frame 28.
    As recorded, frames 20-28 are a clean small-bowl segment of 8 frames, its last one a completion to learn; with
    the flags aligned to the labels (``Episode.accident_flags``, which ``data.episode_segments`` reads for non-gt
    sources) it is one accident."""
    labels = ["pick and place the small bowl"] * 28 + ["right the fallen cup"] * 40
    flags = np.zeros(68, bool)
    flags[:20] = True
    assert [(s.start, s.end, s.anomalous) for s in find_segments(labels, flags)] == [
        (0, 20, True), (20, 28, False), (28, 68, False)]
    ep = Episode(dataset=None, index=0, meta={"length": 68},  # type: ignore[arg-type]
                 columns={"anomaly_gt": flags, "subtask_auto": np.array(labels, dtype=object)})
    assert (ep.accident_flags("gt") == flags).all()
    aligned = ep.accident_flags("auto")
    assert [(s.start, s.end, s.anomalous) for s in find_segments(labels, aligned)] == [(0, 28, True), (28, 68, False)]
