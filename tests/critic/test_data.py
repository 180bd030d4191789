"""Labels of a recorded dataset: segments from the subtask column, targets, the <aci> window, frame selection."""

import numpy as np

from services.common.learned.training import split_episodes
from services.critic.learned import data as D
from tests.critic.conftest import ACCIDENT_AT, ACCIDENT_END
from trisystem.dataset.reader import open_dataset


def test_labels_of_a_recorded_dataset(synthetic_dataset):
    ds = open_dataset(synthetic_dataset)
    segs = D.episode_segments(ds)
    assert [len(s) for s in segs.values()] == [3, 4, 3, 3]
    bad = segs[1][1]
    assert (bad.start, bad.end, bad.onset) == (30, 30 + ACCIDENT_END, 30 + ACCIDENT_AT)  # the drop pins the onset
    train, val = split_episodes(ds.num_episodes, 0.25, seed=0)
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
    assert all(p.text for p in picks) and not any(p.other for p in picks)
    assert sum(p.text == "<aci>" for p in picks) == ACCIDENT_END - ACCIDENT_AT  # all kept despite the stride
    assert np.isnan(el.value[:30]).sum() == 0
    # asked about the large bowl on the small bowl's first frame (episode 0: large bowl 0-30, then small bowl):
    # the large bowl is done and never tried again
    first = labels[0]
    assert first.subtask[30] != "pick and place the large bowl"
    assert first.other["pick and place the large bowl"][30] == 0.0
    assert np.isnan(first.other["pick and place the large bowl"][:30]).all()  # its own frames: not "other"
    with_other = D.select_frames(labels, stride=4, other_stride=8)
    others = [p for p in with_other if p.other]
    assert others and len(with_other) == len(picks) + len(others)
    for p in others:
        el_p = labels[p.episode]
        assert p.subtask != el_p.subtask[p.frame] and p.frame % 8 == 0
        assert p.value == el_p.other[p.subtask][p.frame] and p.text == str(round((p.value + 1) * 100))


def test_accident_frames_from_faults():
    faults = ["", "missed_grasp", "missed_grasp", "", "drop", "drop", "", "push"]
    assert D.accident_frames(faults) == [1, 4, 7]
    assert D.accident_frames(faults, push_frame=6) == [1, 4, 6, 7]
    assert D.accident_frames(faults, push_frame=-1) == [1, 4, 7]
