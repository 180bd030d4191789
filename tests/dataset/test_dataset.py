"""The LeRobot v3.0 recorder: round trips through pyarrow, HF datasets and PyAV; metadata matches the files."""

from __future__ import annotations

import json

import av
import datasets
import numpy as np
import pyarrow.parquet as pq
import pytest

from trisystem import vocabulary
from trisystem.dataset.columns import INFO_PATH, NO_SUBTASK_INDEX, STATS_PATH, TASKS_PATH, DatasetConfig, subtask_index
from trisystem.dataset.reader import LeRobotDataset
from trisystem.dataset.writeback import drop_columns, write_frame_columns, write_subtask_labels, written_back
from trisystem.dataset.writer import DatasetWriter

VOCAB = vocabulary.load()
CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def _frame(t: int, cam: int, size: int = 224) -> np.ndarray:
    """A codec-friendly synthetic frame: smooth gradients and a moving square."""
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([(x + 3 * t) % 256, (y + 40 * cam) % 256, np.full_like(x, 60 + 20 * cam)], axis=-1)
    img[40:80, 20 + 2 * t:60 + 2 * t] = (240, 240, 240)
    return img.astype(np.uint8)


def _record(root, lengths=(25, 18), seed=0, append=False, config=None):
    """Write synthetic episodes; returns what was written, per episode."""
    rng = np.random.default_rng(seed)
    written = []
    with DatasetWriter(root, config or DatasetConfig(), append=append) as w:
        for n in lengths:
            ep = w.begin_episode()
            state = rng.standard_normal((n, 14)).astype(np.float32)
            action = rng.standard_normal((n, 14)).astype(np.float32)
            subtasks = [VOCAB.subtasks[(i * 3) // n].text if i < n - 2 else "" for i in range(n)]
            anomaly = [i >= n - 5 for i in range(n)]
            fault = ["drop" if a else "" for a in anomaly]
            for i in range(n):
                w.add_frame(state[i], action[i], {c: _frame(i, k) for k, c in enumerate(CAMS)},
                            subtask=subtasks[i], anomaly=anomaly[i], fault=fault[i])
            w.end_episode(scenario="ordered", seed=ep, success=True)
            written.append(dict(state=state, action=action, subtasks=subtasks, anomaly=anomaly, fault=fault,
                                frames={c: np.stack([_frame(i, k) for i in range(n)]) for k, c in enumerate(CAMS)}))
    return written


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "ds"
    return root, _record(root)


def test_reader_round_trip(dataset):
    root, written = dataset
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 2 and ds.tasks == {0: VOCAB.instruction} and ds.cameras == CAMS
    for i, w in enumerate(written):
        ep = ds.episode(i)
        assert np.array_equal(ep.state, w["state"]) and ep.state.dtype == np.float32
        assert np.array_equal(ep.action, w["action"])
        assert list(ep.subtask()) == w["subtasks"]
        assert list(ep.subtask_index()) == [subtask_index(s) for s in w["subtasks"]]
        assert ep.subtask_index()[-1] == NO_SUBTASK_INDEX
        assert list(ep.anomaly) == w["anomaly"] and list(ep.fault) == w["fault"]
        assert np.allclose(ep.timestamp, np.arange(ep.length) / 20)
        assert list(ep.columns["frame_index"]) == list(range(ep.length))
        assert ep.meta["scenario"] == "ordered" and ep.meta["seed"] == i and ep.meta["success"]
        for cam in CAMS:
            video = ep.video(cam)
            assert video.shape == w["frames"][cam].shape
            err = np.abs(video.astype(np.int16) - w["frames"][cam])
            assert err.mean() < 3.0 and np.percentile(err, 99) < 30, (cam, err.mean())


def test_pyarrow_and_datasets_load_the_same_values(dataset, tmp_path):
    root, written = dataset
    files = [str(p) for p in LeRobotDataset(root).data_files()]
    table = pq.read_table(files)
    hf = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(tmp_path))
    state = np.concatenate([w["state"] for w in written])
    assert np.array_equal(np.asarray(table.column("observation.state").to_pylist(), dtype=np.float32), state)
    assert np.array_equal(np.asarray(hf["observation.state"], dtype=np.float32), state)
    assert np.array_equal(np.asarray(hf["action"], dtype=np.float32), np.concatenate([w["action"] for w in written]))
    assert hf["index"] == list(range(len(state)))
    assert hf["subtask_gt"] == sum((w["subtasks"] for w in written), [])
    assert hf["episode_index"] == [0] * 25 + [1] * 18


def test_info_json_matches_the_files(dataset):
    root, written = dataset
    info = json.loads((root / INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 2 and info["total_frames"] == 43 and info["total_tasks"] == 1
    feats = info["features"]
    video_feats = {k for k, f in feats.items() if f["dtype"] == "video"}
    assert video_feats == {f"observation.images.{c}" for c in CAMS}
    schema = pq.read_schema(root / info["data_path"].format(chunk_index=0, file_index=0))
    assert set(schema.names) == set(feats) - video_feats
    for name in schema.names:
        field = schema.field(name)
        dtype = feats[name]["dtype"]
        if feats[name]["shape"] != [1]:
            assert field.type.list_size == feats[name]["shape"][0] and str(field.type.value_type) == "float"
        else:
            assert {"float32": "float", "int64": "int64", "bool": "bool", "string": "string"}[dtype] == str(field.type)
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for key in video_feats:
        path = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            assert (s.width, s.height) == tuple(feats[key]["shape"][:2])
            n = sum(1 for _ in c.decode(s))
        assert n == info["total_frames"]
        assert episodes[1][f"videos/{key}/from_timestamp"] == pytest.approx(25 / 20)
        assert episodes[1][f"videos/{key}/to_timestamp"] == pytest.approx(43 / 20)
    assert [e["dataset_from_index"] for e in episodes] == [0, 25]
    assert [e["dataset_to_index"] for e in episodes] == [25, 43]
    stats = json.loads((root / STATS_PATH).read_text())
    state = np.concatenate([w["state"] for w in written])
    assert np.allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-5)
    assert np.allclose(stats["observation.state"]["std"], state.std(0), atol=1e-5)
    assert stats["observation.state"]["count"] == [43]
    assert np.asarray(stats["observation.images.cam_high"]["mean"]).shape == (3, 1, 1)
    tasks = pq.read_table(root / TASKS_PATH).to_pandas()
    assert tasks.loc[VOCAB.instruction, "task_index"] == 0


def test_subtask_write_back_round_trip(tmp_path):
    root = tmp_path / "ds"
    written = _record(root, lengths=(12, 9))
    auto = {0: [VOCAB.subtasks[1].text] * 12, 1: [""] * 4 + [VOCAB.subtasks[2].text] * 5}
    assert write_subtask_labels(root, "auto", auto) == ("subtask_auto", "subtask_index_auto")
    ds = LeRobotDataset(root)
    for i in (0, 1):
        ep = ds.episode(i)
        assert list(ep.subtask("auto")) == auto[i]
        assert list(ep.subtask_index("auto")) == [subtask_index(s) for s in auto[i]]
        assert list(ep.subtask("gt")) == written[i]["subtasks"]  # truth untouched
        assert np.array_equal(ep.state, written[i]["state"])
    feats = ds.info["features"]
    assert feats["subtask_auto"]["dtype"] == "string" and feats["subtask_index_auto"]["dtype"] == "int64"
    # rewriting replaces, and episodes not given get the fill value
    write_subtask_labels(root, "auto", {1: [VOCAB.subtasks[0].text] * 9})
    ds = LeRobotDataset(root)
    assert list(ds.episode(0).subtask("auto")) == [""] * 12
    assert list(ds.episode(0).subtask_index("auto")) == [-1] * 12
    assert list(ds.episode(1).subtask("auto")) == [VOCAB.subtasks[0].text] * 9
    with pytest.raises(ValueError, match="reserved"):
        write_frame_columns(root, {"subtask_gt": {0: [""] * 12}}, {"subtask_gt": "string"})
    with pytest.raises(ValueError, match="5 values for 12 frames"):
        write_subtask_labels(root, "auto", {0: [""] * 5})
    with pytest.raises(ValueError, match="not in the vocabulary"):
        write_subtask_labels(root, "auto", {0: ["juggle"] * 12})


def test_append_adds_files_and_keeps_old_episodes(tmp_path):
    root = tmp_path / "ds"
    first = _record(root, lengths=(10,))
    with pytest.raises(FileExistsError, match="append=True"):
        DatasetWriter(root)
    second = _record(root, lengths=(8, 6), seed=1, append=True)
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 3 and ds.info["total_frames"] == 24
    assert [e["data/file_index"] for e in ds.episodes] == [0, 1, 1]
    assert [e["meta/episodes/file_index"] for e in ds.episodes] == [0, 1, 1]
    for i, w in enumerate(first + second):
        ep = ds.episode(i)
        assert np.array_equal(ep.state, w["state"])
        assert ep.video("cam_left_wrist").shape[0] == len(w["state"])
        assert ep.columns["index"][0] == ds.episodes[i]["dataset_from_index"]
    assert ds.stats["action"]["count"] == [24]


def test_discarded_episode_leaves_no_trace(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.begin_episode()
        w.add_frame(np.zeros(14), np.zeros(14), {c: _frame(0, k) for k, c in enumerate(CAMS)})
        w.discard_episode()
        w.begin_episode()
        for i in range(3):
            w.add_frame(np.full(14, i), np.zeros(14), {c: _frame(i, k) for k, c in enumerate(CAMS)})
        w.end_episode()
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 1 and ds.episodes[0]["videos/observation.images.cam_high/file_index"] == 0
    assert ds.episode(0).video("cam_high").shape[0] == 3
    assert ds.episode(0).state[:, 0].tolist() == [0, 1, 2]


def test_bad_frames_are_rejected(tmp_path):
    imgs = {c: _frame(0, k) for k, c in enumerate(CAMS)}
    with DatasetWriter(tmp_path / "ds") as w:
        with pytest.raises(RuntimeError, match="begin_episode"):
            w.add_frame(np.zeros(14), np.zeros(14), imgs)
        w.begin_episode()
        with pytest.raises(ValueError, match=r"shape \(14,\)"):
            w.add_frame(np.zeros(13), np.zeros(14), imgs)
        with pytest.raises(ValueError, match="exactly the cameras"):
            w.add_frame(np.zeros(14), np.zeros(14), {"cam_high": imgs["cam_high"]})
        with pytest.raises(ValueError, match="uint8"):
            w.add_frame(np.zeros(14), np.zeros(14), {**imgs, "cam_high": imgs["cam_high"].astype(np.float32)})
        with pytest.raises(ValueError, match="not in the vocabulary"):
            w.add_frame(np.zeros(14), np.zeros(14), imgs, subtask="juggle the plates")
        with pytest.raises(ValueError, match="no frames"):
            w.end_episode()
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        LeRobotDataset(tmp_path / "nothing")


def test_real_twin_frames_round_trip(tmp_path):
    """40 control periods of the real twin (three rendered cameras) are recorded and read back."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig

    env = TablewareEnv(TwinConfig(render=True))
    spec = env.spec
    config = DatasetConfig(fps=int(spec.control_hz), cameras=spec.cameras, image_size=spec.image_size,
                               joint_names=spec.joint_names)
    states, actions, frames, subtasks = [], [], {c: [] for c in spec.cameras}, []
    try:
        obs = env.reset("ordered", 0)
        with DatasetWriter(tmp_path / "ds", config) as w:
            w.begin_episode()
            for i in range(40):
                action = spec.home.copy()
                action[[0, 7]] = 0.4 * np.sin(i / 8), -0.4 * np.sin(i / 8)  # sweep both waists
                action[[6, 13]] = 0.5 + 0.5 * np.cos(i / 5)
                w.add_frame(obs.state, action, obs.images, timestamp=env.sim_time,
                            subtask=obs.privileged.subtask_in_progress)
                states.append(obs.state.copy())
                actions.append(action.astype(np.float32))
                subtasks.append(obs.privileged.subtask_in_progress)
                for c in spec.cameras:
                    frames[c].append(obs.images[c])
                env.step(action)
                obs = env.observe()
            w.end_episode(scenario="ordered", seed=0, success=False)
    finally:
        env.close()
    ep = LeRobotDataset(tmp_path / "ds").episode(0)
    assert np.array_equal(ep.state, np.stack(states)) and np.array_equal(ep.action, np.stack(actions))
    assert list(ep.subtask()) == subtasks and subtasks[0] == VOCAB.subtasks[0].text
    assert np.allclose(ep.timestamp, np.arange(40) * 0.05, atol=1e-4)
    for c in spec.cameras:
        err = np.abs(ep.video(c).astype(np.int16) - np.stack(frames[c]))
        assert err.mean() < 3.0, (c, err.mean())  # crf 18: ~1-2.5 levels of 255, by how textured the view is


def test_written_back_columns_are_dropped_before_an_append(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, DatasetConfig(image_size=32)) as w:
        w.begin_episode()
        for t in range(4):
            w.add_frame(np.zeros(14), np.zeros(14), {c: _frame(t, k, 32) for k, c in enumerate(CAMS)},
                        subtask=VOCAB.subtasks[0].text)
        w.end_episode(scenario="x", seed=0)
    write_subtask_labels(root, "auto", {0: [VOCAB.subtasks[0].text] * 4})
    assert written_back(root) == ["subtask_auto", "subtask_index_auto"]
    with pytest.raises(ValueError, match="written-back columns"):
        DatasetWriter(root, append=True)
    drop_columns(root, written_back(root))
    assert written_back(root) == [] and "subtask_auto" not in pq.read_table(LeRobotDataset(root).data_files()[0]
                                                                              ).column_names
    with DatasetWriter(root, append=True) as w:
        w.begin_episode()
        w.add_frame(np.zeros(14), np.zeros(14), {c: _frame(0, k, 32) for k, c in enumerate(CAMS)})
        w.end_episode(scenario="x", seed=1)
    assert LeRobotDataset(root).num_episodes == 2
    with pytest.raises(ValueError, match="recorded"):
        drop_columns(root, ["subtask_gt"])


def test_environment_state_round_trips_and_appends_only_alike(tmp_path):
    names = ("cup_a.x", "cup_a.y", "cup_a.z", "cup_a.up")
    config = DatasetConfig(environment_names=names)
    root = tmp_path / "ds"
    imgs = {c: _frame(0, k) for k, c in enumerate(CAMS)}
    env = np.arange(12, dtype=np.float32).reshape(3, 4)
    with DatasetWriter(root, config) as w:
        w.begin_episode()
        with pytest.raises(ValueError, match=r"environment must have shape \(4,\)"):
            w.add_frame(np.zeros(14), np.zeros(14), imgs)
        for i in range(3):
            w.add_frame(np.zeros(14), np.zeros(14), imgs, environment=env[i])
        w.end_episode()
    ds = LeRobotDataset(root)
    assert ds.info["features"]["observation.environment_state"]["names"] == list(names)
    assert np.array_equal(ds.episode(0).columns["observation.environment_state"], env)
    assert ds.stats["observation.environment_state"]["mean"] == [4.0, 5.0, 6.0, 7.0]
    with DatasetWriter(root, append=True) as w:  # the config is read back from the dataset, names included
        w.begin_episode()
        w.add_frame(np.zeros(14), np.zeros(14), imgs, environment=env[0])
        w.end_episode()
    assert LeRobotDataset(root).num_episodes == 2
    with pytest.raises(ValueError, match="environment state"):
        DatasetWriter(root, DatasetConfig(), append=True)
    with DatasetWriter(tmp_path / "plain") as w:
        w.begin_episode()
        with pytest.raises(ValueError, match="names no environment_names"):
            w.add_frame(np.zeros(14), np.zeros(14), imgs, environment=env[0])


def test_the_environment_state_is_recorded_not_written_back(tmp_path):
    root = tmp_path / "ds"
    imgs = {c: _frame(0, k) for k, c in enumerate(CAMS)}
    with DatasetWriter(root, DatasetConfig(environment_names=("cup_a.x",))) as w:
        w.begin_episode()
        w.add_frame(np.zeros(14), np.zeros(14), imgs, environment=np.zeros(1))
        w.end_episode()
    assert written_back(root) == []
