"""Labels of a recorded dataset: segments from the subtask column, targets, the <aci> window, frame selection."""

import numpy as np

from services.critic.learned import data as D
from tests.critic.conftest import ACCIDENT_AT, ACCIDENT_END


def test_labels_of_a_recorded_dataset(synthetic_dataset):
    ds = D.open_dataset(synthetic_dataset)
    segs = D.episode_segments(ds)
    assert [len(s) for s in segs.values()] == [3, 4, 3, 3]
    bad = segs[1][1]
    assert (bad.start, bad.end, bad.onset) == (30, 30 + ACCIDENT_END, 30 + ACCIDENT_AT)  # the drop pins the onset
    train, val = D.split_episodes(ds.num_episodes, 0.25, seed=0)
    assert len(val) == 1 and sorted(train + val) == [0, 1, 2, 3]
    lmax = D.corpus_lmax(ds, [0, 1, 2, 3], "gt", D.DEFAULT_LABELS)
    assert lmax["pick and place the large bowl"] == 30.0
    labels = D.label_episodes(ds, segs, lmax)
    el = labels[1]
    assert el.text[0] == "3" and el.text[29] == "100"  # 1/30 -> bin 3, last frame -> bin 100
    assert list(el.text[30:30 + ACCIDENT_AT]) == [""] * ACCIDENT_AT  # before the accident: no target
    assert set(el.text[30 + ACCIDENT_AT:30 + ACCIDENT_END]) == {"<aci>"}
    assert el.extra == ()  # a retry of the same subtask follows: its frames are its own progress
    assert el.text[30 + ACCIDENT_END] != "<aci>"
    picks = D.select_frames(labels, stride=4)
    assert all(t for _, _, _, t in picks)
    assert sum(t == "<aci>" for _, _, _, t in picks) == ACCIDENT_END - ACCIDENT_AT  # all kept despite the stride
    assert np.isnan(el.value[:30]).sum() == 0


def test_accident_frames_from_faults():
    faults = ["", "missed_grasp", "missed_grasp", "", "drop", "drop", "", "push"]
    assert D.accident_frames(faults) == [1, 4, 7]
    assert D.accident_frames(faults, push_frame=6) == [1, 4, 6, 7]
    assert D.accident_frames(faults, push_frame=-1) == [1, 4, 7]
