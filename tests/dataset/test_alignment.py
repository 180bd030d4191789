"""The twin's accidents aligned with automatic labels (trisystem.dataset.alignment), and where they come from."""

from __future__ import annotations

import dataclasses

import numpy as np

from trisystem.dataset.alignment import TOLERANCE, align_intervals, flag_runs, interval_flags
from trisystem.dataset.reader import Episode

LARGE, SMALL, RIGHT = "large bowl", "small bowl", "right the cup"


def test_labels_that_lag_the_accident_take_its_edges() -> None:
    """Ep 111 of the paper set: the twin's small-bowl attempt (147-152) ended in a push; the automatic labels name
    the small bowl from 150 and righting the cup from 165. The accident becomes 150-165: no flagged piece of the
    large bowl just as it was placed, no clean piece of the small bowl after the push."""
    labels = [LARGE] * 150 + [SMALL] * 15 + [RIGHT] * 30
    assert align_intervals(labels, [(147, 152)], tolerance=50) == [(150, 165)]
    flags = np.zeros(len(labels), bool)
    flags[147:152] = True
    ep = Episode(dataset=None, index=0, meta={"length": len(labels)},  # type: ignore[arg-type]
                 columns={"anomaly_gt": flags, "subtask_auto": np.array(labels, dtype=object)})
    assert TOLERANCE == 50 and ep.accidents("auto") == [(150, 165)] and ep.accidents("gt") == [(147, 152)]
    assert flag_runs(ep.accident_flags("auto")) == [(150, 165)]
    assert flag_runs(interval_flags([(2, 4), (7, 9)], 10)) == [(2, 4), (7, 9)]


def test_an_accident_far_from_any_label_boundary_stays() -> None:
    """A missed grasp and its retry carry one label: the accident's end is the retry's start and does not move."""
    labels = [LARGE] * 200
    assert align_intervals(labels, [(0, 90)], tolerance=50) == [(0, 90)]
    assert align_intervals(labels, [(0, 90), (120, 170)], tolerance=50) == [(0, 90), (120, 200)]


def test_an_interval_never_vanishes_or_reaches_back() -> None:
    labels = [LARGE] * 10 + [SMALL] * 10
    assert align_intervals(labels, [(2, 4), (5, 8)], tolerance=50) == [(0, 10), (10, 20)]


def test_accidents_in_a_row_end_where_the_twin_recorded_them() -> None:
    """A push, then a failed righting: the twin's anomaly flags are one run over both attempts, its attempt records
    end each, so the first accident is not lost in the run."""
    anomaly = np.zeros(60, bool)
    anomaly[0:40] = True
    ep = Episode(dataset=None, index=0, columns={"anomaly_gt": anomaly},  # type: ignore[arg-type]
                 meta={"length": 60, "segments/start": [0, 20, 40], "segments/end": [20, 40, 60],
                       "segments/outcome": ["anomaly", "anomaly", "completed"]})
    assert ep.accidents() == [(0, 20), (20, 40)]
    assert dataclasses.replace(ep, meta={"length": 60}).accidents() == [(0, 40)]  # no records: the flags' runs
