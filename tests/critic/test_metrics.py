"""Evaluation figures and calibration rules on hand-made predictions (no model)."""

import dataclasses

import numpy as np
import pytest

from services.critic.learned.calibrate import calibrate_aci_threshold, calibrate_subtask, longest_stall, trigger_error
from services.critic.learned.data import EpisodeLabels
from services.critic.learned.labels import Segment
from services.critic.learned.metrics import (
    EpisodePredictions,
    MetricConfig,
    OtherAnswers,
    aci_events,
    compute,
    preemptions,
    spearman,
)
from trisystem.aci_gate import GateConfig


def _episode(n: int = 100) -> EpisodeLabels:
    segs = (Segment(0, "a", 0, 40), Segment(0, "b", 40, 60, onset=45, onset_recorded=True), Segment(0, "b", 60, 100))
    subtask = np.array(["a"] * 40 + ["b"] * 60, dtype=object)
    text = np.full(n, "", dtype=object)
    value = np.full(n, np.nan)
    aci = np.zeros(n, bool)
    value[:40] = np.arange(1, 41) / 40 - 1
    value[60:] = np.arange(1, 41) / 40 - 1
    text[:40] = text[60:] = "50"
    text[45:60] = "<aci>"
    aci[45:60] = True
    return EpisodeLabels(0, n, segs, subtask, text, value, aci, np.r_[np.zeros(40), np.ones(20), np.zeros(40)] > 0,
                         {"success": True})


def test_spearman():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman([1, 2, 3], [5, 5, 5]) == 0.0
    assert spearman([1, 2, 3, 4], [1, 1, 2, 2]) == pytest.approx(0.894427, abs=1e-5)


def test_perfect_critic_meets_every_goal():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    kind[45:60] = "anomaly"
    value = np.where(kind == "progress", el.value, np.nan)
    value[40:45] = -0.9
    fig = compute([EpisodePredictions(el, kind, value)])
    assert fig["voc"] == pytest.approx(1.0) and fig["value_mae"] == pytest.approx(0.0)
    assert fig["aci_onsets"] == 1 and fig["aci_recall"] == 1.0 and fig["false_alarms"] == 0
    c = fig["completion"]
    assert c["segments"] == 2 and c["missed"] == 0
    assert c["median_error_frames"] == -1.0  # V = -1/40 > -0.041 one frame before the end
    assert fig["per_subtask"]["b"]["aci_onsets"] == 1 and fig["per_subtask"]["b"]["aci_recall"] == 1.0
    assert fig["per_subtask"]["a"]["completions"] == 1 and fig["per_subtask"]["a"]["completion_triggered_rate"] == 1
    assert fig["voc_ci95"] == pytest.approx((1.0, 1.0))


def test_every_rate_carries_its_interval():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    kind[10:13] = "anomaly"  # a false alarm in one of the two episodes
    value = np.where(kind == "progress", el.value, -0.5)
    clean = np.where(kind == "progress", el.value, np.nan)
    clean_kind = np.full(100, "progress", dtype=object)
    fig = compute([EpisodePredictions(el, kind, value), EpisodePredictions(el, clean_kind, clean)])
    assert fig["false_alarms_per_episode"] == 0.5
    lo, hi = fig["false_alarms_per_episode_ci95"]
    assert lo == 0.0 and hi == 1.0  # two episodes: the bootstrap sees 0, 1 or 2 alarms in 2
    lo, hi = fig["aci_recall_ci95"]
    assert fig["aci_recall"] == 0.0 and lo == 0.0 and 0.5 < hi < 0.9  # Wilson, 0 of 2
    assert set(fig["per_subtask"]) == {"a", "b"}
    assert fig["per_subtask"]["b"]["aci_recall_ci95"] == pytest.approx(fig["aci_recall_ci95"])


def test_late_detection_and_false_alarm_are_counted():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    kind[57] = "anomaly"  # 12 frames after the onset: too late
    kind[10:13] = "anomaly"  # one false alarm event of three frames
    value = np.where(kind == "progress", el.value, -0.5)
    fig = compute([EpisodePredictions(el, kind, value)])
    assert fig["aci_recall"] == 0.0
    assert fig["false_alarms"] == 1 and aci_events(kind) == [10, 57]
    # What the Critic said about the accident's subtask (asked past a segment's end too) decides recall.
    asked = np.zeros(56 - 40)
    asked[50 - 40:52 - 40] = 1.0
    caught = EpisodePredictions(el, kind, value, onset_p={45: asked})
    assert compute([caught])["aci_recall"] == 1.0


def test_the_metrics_count_what_the_runtime_gate_confirms():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    kind[46] = "anomaly"  # one <aci> at the accident: not confirmed
    kind[10] = "anomaly"  # one doubtful frame: no preemption
    kind[20:23] = "anomaly"  # a false alarm, preempted on its second frame and held on the third
    kind[30] = kind[33] = "anomaly"  # a flicker: two in a window of 5
    value = np.where(kind == "progress", el.value, -0.5)
    pred = EpisodePredictions(el, kind, value)
    assert preemptions(kind[18:24] == "anomaly", GateConfig(2, 2)).tolist() == [0, 0, 0, 1, 2, 0]
    pairs = compute([pred], config=MetricConfig(gate=GateConfig(confirm=2, window=2)))
    assert pairs["aci_recall"] == 0.0 and pairs["false_alarms"] == 1 and aci_events(kind, GateConfig(2, 2)) == [21]
    five = compute([pred], config=MetricConfig(gate=GateConfig(confirm=2, window=5)))
    assert five["aci_recall"] == 0.0 and five["false_alarms"] == 2 and aci_events(kind, GateConfig(2, 5)) == [21, 33]
    letter = compute([pred], config=MetricConfig(gate=GateConfig(confirm=1, window=1, rearm=1)))
    assert letter["aci_recall"] == 1.0 and letter["false_alarms"] == 4
    one_run = compute([pred], config=MetricConfig(gate=GateConfig(confirm=1, window=1)))
    assert one_run["false_alarms"] == 3  # 30 and 33 are one run: 33 comes before 5 ticks without <aci>
    kind[52] = kind[55] = "anomaly"  # confirmed on frame 55 = onset + 10: just in time
    assert compute([EpisodePredictions(el, kind, value)], config=MetricConfig())["aci_recall"] == 1.0


def test_an_accident_without_a_recorded_moment_makes_its_whole_attempt_its_zone():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    kind[41:43] = "anomaly"  # inside the failing attempt, before its labelled window (45..)
    value = np.where(kind == "progress", el.value, -0.5)
    assert compute([EpisodePredictions(el, kind, value)])["false_alarms"] == 1  # a pinned onset: too early
    segs = (el.segments[0], Segment(0, "b", 40, 60, onset=45, onset_recorded=False), el.segments[2])
    fig = compute([EpisodePredictions(dataclasses.replace(el, segments=segs), kind, value)])
    assert fig["false_alarms"] == 0 and fig["aci_before_window"] == 1


def test_rethreshold_and_aci_threshold_calibration():
    el = _episode()
    kind = np.full(100, "progress", dtype=object)
    p = np.full(100, 0.1)
    p[45:50] = 0.85  # the accident
    p[20:22] = 0.6  # two doubtful frames: a false alarm at thresholds up to 0.6
    pred = EpisodePredictions(el, kind, el.value.copy(), p, np.nan_to_num(el.value, nan=-0.5), {45: p[40:56]},
                              aci_threshold=1.0)
    assert compute([pred.rethreshold(0.5)])["false_alarms"] == 1
    assert compute([pred.rethreshold(0.7)])["aci_recall"] == 1.0
    assert compute([pred.rethreshold(0.9)])["aci_recall"] == 0.0
    assert calibrate_aci_threshold([pred])["aci_threshold"] == 0.8  # highest threshold with recall 1, no alarm


def test_tau_and_stall_calibration():
    ramp = np.linspace(-1, 0, 50)
    assert trigger_error(ramp, -0.041) == -2 and trigger_error(ramp, -0.001) == 0 and trigger_error(ramp, 0.5) is None
    assert longest_stall(np.array([-1, -0.5, -0.5, -0.5, -0.2, np.nan, -0.1])) == 2
    early = ramp.copy()
    early[40:] = -0.02  # a plateau just below completion: any tau under -0.02 fires 9 frames early on it
    cal = calibrate_subtask([ramp, early], lmax=50.0)
    # tau = -0.025 (bin >= 98): early by 1 and 9 frames, doubled: mean 10, beats never firing on the plateau (50)
    assert cal["tau_succ"] == pytest.approx(-0.025) and cal["missed"] == 0 and cal["segments"] == 2
    assert calibrate_subtask([np.full(20, -0.8)], lmax=20.0)["tau_succ"] == -0.041  # never fires: the default


def test_questions_about_a_subtask_that_does_not_run():
    el = _episode()
    other_a = np.full(100, np.nan)
    other_a[40:] = 0.0  # "a" is done from frame 40 on
    other_b = np.full(100, np.nan)
    other_b[:40] = -1.0  # "b" is far from done while "a" runs
    el = dataclasses.replace(el, other={"a": other_a, "b": other_b})
    kind = np.full(100, "progress", dtype=object)
    value = np.where(np.isnan(el.value), -0.5, el.value)
    answers = OtherAnswers(np.array([0, 10, 20, 50]), ("b", "b", "b", "a"),
                           np.array(["progress", "progress", "anomaly", "progress"], dtype=object),
                           np.array([-0.01, -0.9, np.nan, -0.02]))
    fig = compute([EpisodePredictions(el, kind, value, other=answers)])["other_subtask"]
    assert fig["questions"] == 4 and fig["aci_rate"] == 0.25
    assert fig["false_completion_rate"] == 0.5  # "b" said done at frame 0 (truth -1); right at frame 10
    assert fig["value_mae"] == pytest.approx((0.99 + 0.1 + 0.02) / 3)
    assert compute([EpisodePredictions(el, kind, value)])["other_subtask"]["questions"] == 0
