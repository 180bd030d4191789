"""Recorded episodes in the LeRobot dataset layout v3.0 (written and read without the ``lerobot`` package).

Layout under a dataset root::

    meta/info.json                                   schema, fps, path templates, totals
    meta/stats.json                                  per-feature min/max/mean/std/count over the dataset
    meta/tasks.parquet                               task string (index "task") -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet         one row per episode: length, tasks, data/video file pointers,
                                                     per-episode video from/to timestamps, per-episode stats
    data/chunk-XXX/file-XXX.parquet                  frames of many episodes, one row group per episode
    videos/observation.images.<cam>/chunk-XXX/file-XXX.mp4   frames of many episodes, concatenated

Per-frame columns are LeRobot's (``observation.state``, ``action``, ``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``) plus this project's ground truth from the twin, named with a ``_gt``
suffix so that they are never mistaken for labels a pipeline produced: ``subtask_gt`` (string, "" for none),
``subtask_index_gt`` (index into ``vocabulary.load().all_texts``, -1 for none), ``anomaly_gt`` (bool) and
``fault_gt`` (fault kind, "" for none). The annotation pipeline writes ``subtask_<source>`` /
``subtask_index_<source>`` columns of the same format beside them with :func:`write_subtask_labels`; readers pick a
source with :meth:`Episode.subtask`.

Video frames are streamed to one encoder per camera as they arrive, so memory stays flat over a long collection;
only an episode's low-dimensional rows are held until the episode ends.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from trisystem import vocabulary
from trisystem.video import Mp4Writer, pick_video_codec

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
IMAGE_KEY_PREFIX = "observation.images."

GT_SOURCE = "gt"
# Columns every frame carries; the write-back API refuses to touch them.
LEROBOT_COLUMNS = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")
GT_COLUMNS = ("subtask_gt", "subtask_index_gt", "anomaly_gt", "fault_gt")
NO_SUBTASK_INDEX = -1

_ARROW_TYPES: dict[str, pa.DataType] = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
_FILL: dict[str, Any] = {"float32": float("nan"), "float64": float("nan"), "int64": -1, "bool": False, "string": ""}
_NUMERIC_STATS = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")


def video_key(camera: str) -> str:
    """The LeRobot feature key of a camera's video stream, e.g. ``observation.images.cam_high``."""
    return IMAGE_KEY_PREFIX + camera


def subtask_columns(source: str = GT_SOURCE) -> tuple[str, str]:
    """The (text, index) column names of per-frame subtask labels from ``source`` ("gt", "auto", ...)."""
    if not source or not source.replace("_", "").isalnum():
        raise ValueError(f"label source must be a non-empty identifier, got {source!r}")
    return f"subtask_{source}", f"subtask_index_{source}"


def subtask_index(text: str, vocab: vocabulary.Vocabulary | None = None) -> int:
    """Index of a subtask string in ``vocab.all_texts``; -1 for "" (no subtask). ``ValueError`` if unknown."""
    if not text:
        return NO_SUBTASK_INDEX
    texts = (vocab or vocabulary.load()).all_texts
    try:
        return texts.index(text)
    except ValueError:
        raise ValueError(f"subtask {text!r} is not in the vocabulary") from None


@dataclass
class DatasetConfig:
    """What a recording holds and how it is encoded."""

    fps: int = 20
    cameras: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    image_size: int = 224
    joint_names: tuple[str, ...] = tuple(f"joint_{i}" for i in range(14))
    robot_type: str = "aloha_twin"
    codec: str = field(default_factory=pick_video_codec)
    crf: int = 18  # near-visually-lossless for libx264; ignored by mpeg4 (uses qscale)
    gop: int = 20  # keyframe every second: episodes start within one GOP of a keyframe, so seeking stays cheap
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100
    video_files_size_in_mb: int = 200
    image_stats_stride: int = 5  # image statistics from every 5th frame (stats are for normalization, not exact)

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        if self.image_size <= 0 or self.image_size % 2:
            raise ValueError(f"image_size must be a positive even number (yuv420p), got {self.image_size}")
        if len(self.joint_names) == 0:
            raise ValueError("joint_names must not be empty")


def _chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    return n // chunks_size, n % chunks_size


class _RunningStats:
    """Min, max, mean, std and count of a feature over frames, accumulated without keeping the frames."""

    def __init__(self) -> None:
        self.count = 0
        self.sum: np.ndarray | None = None
        self.sumsq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, x: np.ndarray, n: int) -> None:
        """Add ``n`` samples already reduced to their per-element sum (``x[0]``), sum of squares, min and max."""
        s, sq, lo, hi = x
        if self.sum is None:
            self.sum, self.sumsq, self.min, self.max = s.copy(), sq.copy(), lo.copy(), hi.copy()
        else:
            self.sum += s
            self.sumsq += sq
            self.min = np.minimum(self.min, lo)
            self.max = np.maximum(self.max, hi)
        self.count += n

    def add_rows(self, rows: np.ndarray) -> None:
        rows = rows.astype(np.float64).reshape(len(rows), -1)
        self.add(np.stack([rows.sum(0), (rows**2).sum(0), rows.min(0), rows.max(0)]), len(rows))

    def merge(self, other: _RunningStats) -> None:
        if other.count:
            self.add(np.stack([other.sum, other.sumsq, other.min, other.max]), other.count)

    def as_dict(self, shape: tuple[int, ...]) -> dict[str, list]:
        if not self.count:
            raise ValueError("no samples for statistics")
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sumsq / self.count - mean**2, 0.0))
        return {
            "min": self.min.reshape(shape).tolist(),
            "max": self.max.reshape(shape).tolist(),
            "mean": mean.reshape(shape).tolist(),
            "std": std.reshape(shape).tolist(),
            "count": [int(self.count)],
        }


class _ImageStats(_RunningStats):
    """Per-channel statistics of frames scaled to [0, 1], LeRobot's image-stat convention (shape (3, 1, 1))."""

    def add_image(self, img: np.ndarray) -> None:
        px = img.reshape(-1, 3).astype(np.float64) / 255.0
        self.add(np.stack([px.sum(0), (px**2).sum(0), px.min(0), px.max(0)]), len(px))


def _frame_schema(joint_count: int) -> pa.Schema:
    vec = pa.list_(pa.float32(), joint_count)
    return pa.schema([
        ("observation.state", vec),
        ("action", vec),
        ("timestamp", pa.float32()),
        ("frame_index", pa.int64()),
        ("episode_index", pa.int64()),
        ("index", pa.int64()),
        ("task_index", pa.int64()),
        ("subtask_gt", pa.string()),
        ("subtask_index_gt", pa.int64()),
        ("anomaly_gt", pa.bool_()),
        ("fault_gt", pa.string()),
    ])


def _features(config: DatasetConfig) -> dict[str, dict[str, Any]]:
    names = list(config.joint_names)
    n = len(names)
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [n], "names": names},
        "action": {"dtype": "float32", "shape": [n], "names": names},
    }
    for cam in config.cameras:
        feats[video_key(cam)] = {
            "dtype": "video",
            "shape": [config.image_size, config.image_size, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": config.image_size,
                "video.width": config.image_size,
                "video.codec": "h264" if config.codec in ("libx264", "h264") else config.codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": config.fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    for key in ("timestamp",):
        feats[key] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        feats[key] = {"dtype": "int64", "shape": [1], "names": None}
    feats["subtask_gt"] = {"dtype": "string", "shape": [1], "names": None}
    feats["subtask_index_gt"] = {"dtype": "int64", "shape": [1], "names": None}
    feats["anomaly_gt"] = {"dtype": "bool", "shape": [1], "names": None}
    feats["fault_gt"] = {"dtype": "string", "shape": [1], "names": None}
    return feats


@dataclass
class _EpisodeBuffer:
    task: str
    states: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    subtasks: list[str] = field(default_factory=list)
    anomalies: list[bool] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    image_stats: dict[str, _ImageStats] = field(default_factory=dict)
    video_from: dict[str, int] = field(default_factory=dict)


class DatasetWriter:
    """Writes episodes into a LeRobot v3.0 dataset directory, streaming video frames as they come.

    Use as a context manager, or call :meth:`close` (it finalizes the mp4 files and writes the metadata)::

        with DatasetWriter(root, config) as w:
            w.begin_episode(task=vocab.instruction)
            for ...: w.add_frame(state, action, images, subtask=..., anomaly=..., fault=...)
            w.end_episode(scenario="ordered", seed=0, success=True)

    ``append=True`` adds episodes to an existing dataset (new data/video/episode files; existing files untouched).
    """

    def __init__(self, root: str | Path, config: DatasetConfig | None = None, append: bool = False) -> None:
        self.root = Path(root)
        self._vocab = vocabulary.load()
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._stats: dict[str, _RunningStats] = {}
        self._ep: _EpisodeBuffer | None = None
        self._closed = False
        if (self.root / INFO_PATH).exists():
            if not append:
                raise FileExistsError(f"{self.root} already holds a dataset; pass append=True to add episodes")
            self._load_existing(config)
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise FileExistsError(f"{self.root} is not empty and holds no dataset ({INFO_PATH} missing)")
            self.config = config or DatasetConfig()
            self._prior_episodes = 0
            self._prior_frames = 0
            self._data_file_n = 0
            self._video_file_n = 0
            self._episodes_file_n = 0
        self._schema = _frame_schema(len(self.config.joint_names))
        self._data_writer: pq.ParquetWriter | None = None
        self._data_path: Path | None = None
        self._data_episodes = 0  # episodes in the open data file
        self._videos: dict[str, Mp4Writer] = {}
        self._video_episodes = 0  # episodes in the open video files

    # --- lifecycle -------------------------------------------------------------------------------------------

    def _load_existing(self, config: DatasetConfig | None) -> None:
        info = json.loads((self.root / INFO_PATH).read_text())
        if info.get("codebase_version") != CODEBASE_VERSION:
            raise ValueError(f"cannot append to a {info.get('codebase_version')} dataset, only {CODEBASE_VERSION}")
        cams = tuple(k[len(IMAGE_KEY_PREFIX):] for k, f in info["features"].items() if f["dtype"] == "video")
        first_video = info["features"][video_key(cams[0])]
        existing = DatasetConfig(
            fps=info["fps"], cameras=cams, image_size=first_video["shape"][0],
            joint_names=tuple(info["features"]["observation.state"]["names"]), robot_type=info["robot_type"],
            chunks_size=info["chunks_size"], data_files_size_in_mb=info["data_files_size_in_mb"],
            video_files_size_in_mb=info["video_files_size_in_mb"],
        )
        if config is not None and (config.fps, config.cameras, config.image_size, config.joint_names) != (
                existing.fps, existing.cameras, existing.image_size, existing.joint_names):
            raise ValueError("appending needs the same fps, cameras, image size and joints as the existing dataset")
        self.config = config or existing
        extra = sorted(set(info["features"]) - set(_features(self.config)))
        if extra:
            raise ValueError(f"cannot append to a dataset with written-back columns {extra}: new data files would "
                             "lack them; append first, then write the columns back")
        tasks = pq.read_table(self.root / TASKS_PATH).to_pandas()
        self._tasks = {str(t): int(i) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
        meta = _read_episode_table(self.root)
        self._prior_episodes = meta.num_rows
        self._prior_frames = int(sum(meta.column("length").to_pylist()))
        rows = meta.to_pylist()
        self._data_file_n = 1 + max(r["data/chunk_index"] * self.config.chunks_size + r["data/file_index"]
                                    for r in rows)
        self._video_file_n = 1 + max(r[f"videos/{video_key(c)}/chunk_index"] * self.config.chunks_size
                                     + r[f"videos/{video_key(c)}/file_index"] for r in rows for c in cams)
        self._episodes_file_n = 1 + max(r["meta/episodes/chunk_index"] * self.config.chunks_size
                                        + r["meta/episodes/file_index"] for r in rows)
        self._stats = _stats_from_episode_rows(rows, list(_features(self.config)))

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self._ep is not None:
            self._ep = None  # an episode cut short by an error is not recorded
        self.close()

    @property
    def num_episodes(self) -> int:
        """Episodes in the dataset, including those written before an append."""
        return self._prior_episodes + len(self._episodes)

    @property
    def num_frames(self) -> int:
        return self._prior_frames + sum(e["length"] for e in self._episodes)

    # --- episodes --------------------------------------------------------------------------------------------

    def begin_episode(self, task: str | None = None) -> int:
        """Start an episode for ``task`` (default: the vocabulary's instruction); returns its episode index."""
        if self._closed:
            raise RuntimeError("writer is closed")
        if self._ep is not None:
            raise RuntimeError("previous episode not ended; call end_episode() first")
        task = task or self._vocab.instruction
        self._tasks.setdefault(task, len(self._tasks))
        self._ep = _EpisodeBuffer(task=task, image_stats={c: _ImageStats() for c in self.config.cameras})
        self._open_files()
        self._ep.video_from = {c: v.frames for c, v in self._videos.items()}
        return self.num_episodes

    def add_frame(self, state: np.ndarray, action: np.ndarray, images: Mapping[str, np.ndarray],
                  timestamp: float | None = None, subtask: str = "", anomaly: bool = False, fault: str = "") -> None:
        """Record one control period: the observed state, the action applied, every camera's frame, ground truth.

        ``timestamp`` defaults to ``frame_index / fps``. Frames are encoded right away.
        """
        ep = self._require_episode()
        n = len(self.config.joint_names)
        state = np.asarray(state, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        if state.shape != (n,) or action.shape != (n,):
            raise ValueError(f"state and action must have shape ({n},), got {state.shape} and {action.shape}")
        if set(images) != set(self.config.cameras):
            raise ValueError(f"images must hold exactly the cameras {list(self.config.cameras)}, got {sorted(images)}")
        size = self.config.image_size
        for cam, img in images.items():
            if img.shape != (size, size, 3) or img.dtype != np.uint8:
                raise ValueError(f"camera {cam!r}: expected ({size}, {size}, 3) uint8, got {img.shape} {img.dtype}")
        if subtask:
            subtask_index(subtask, self._vocab)  # validates the string now, not at the end of the episode
        frame_index = len(ep.states)
        for cam, img in images.items():
            self._videos[cam].write(np.ascontiguousarray(img))
            if frame_index % self.config.image_stats_stride == 0:
                ep.image_stats[cam].add_image(img)
        ep.states.append(state)
        ep.actions.append(action)
        ep.timestamps.append(frame_index / self.config.fps if timestamp is None else float(timestamp))
        ep.subtasks.append(subtask)
        ep.anomalies.append(bool(anomaly))
        ep.faults.append(fault)

    def set_labels(self, subtasks: Sequence[str], anomalies: Sequence[bool] | None = None,
                   faults: Sequence[str] | None = None) -> None:
        """Replace the current episode's per-frame ground truth (when it is known only after the episode ran)."""
        ep = self._require_episode()
        t = len(ep.states)
        for name, seq in (("subtasks", subtasks), ("anomalies", anomalies), ("faults", faults)):
            if seq is not None and len(seq) != t:
                raise ValueError(f"{name} has {len(seq)} entries for an episode of {t} frames")
        for s in subtasks:
            if s:
                subtask_index(s, self._vocab)
        ep.subtasks = list(subtasks)
        if anomalies is not None:
            ep.anomalies = [bool(a) for a in anomalies]
        if faults is not None:
            ep.faults = [str(f) for f in faults]

    def end_episode(self, **meta: Any) -> int:
        """Write the episode's rows; ``meta`` (e.g. scenario, seed, success) becomes extra episode-metadata columns.

        Returns the episode index. An empty episode is a ``ValueError``.
        """
        ep = self._require_episode()
        length = len(ep.states)
        if length == 0:
            raise ValueError("episode has no frames")
        reserved = {"episode_index", "length", "tasks"}
        if reserved & set(meta):
            raise ValueError(f"episode metadata may not override {sorted(reserved & set(meta))}")
        episode_index = self.num_episodes
        first_index = self.num_frames
        states = np.stack(ep.states)
        actions = np.stack(ep.actions)
        index = np.arange(first_index, first_index + length, dtype=np.int64)
        columns = {
            "observation.state": states,
            "action": actions,
            "timestamp": np.asarray(ep.timestamps, dtype=np.float32),
            "frame_index": np.arange(length, dtype=np.int64),
            "episode_index": np.full(length, episode_index, dtype=np.int64),
            "index": index,
            "task_index": np.full(length, self._tasks[ep.task], dtype=np.int64),
        }
        n = len(self.config.joint_names)
        table = pa.table({
            **{k: (pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), n) if v.ndim == 2 else pa.array(v))
               for k, v in columns.items()},
            "subtask_gt": pa.array(ep.subtasks, type=pa.string()),
            "subtask_index_gt": pa.array([subtask_index(s, self._vocab) for s in ep.subtasks], type=pa.int64()),
            "anomaly_gt": pa.array(ep.anomalies, type=pa.bool_()),
            "fault_gt": pa.array(ep.faults, type=pa.string()),
        }, schema=self._schema)
        self._data_writer.write_table(table)
        self._data_episodes += 1
        self._video_episodes += 1

        ep_stats: dict[str, dict[str, list]] = {}
        for key, values in columns.items():
            rs = _RunningStats()
            rs.add_rows(values)
            shape = (values.shape[1],) if values.ndim == 2 else (1,)
            ep_stats[key] = rs.as_dict(shape)
            self._stats.setdefault(key, _RunningStats()).merge(rs)
        for cam, rs in ep.image_stats.items():
            ep_stats[video_key(cam)] = rs.as_dict((3, 1, 1))
            self._stats.setdefault(video_key(cam), _RunningStats()).merge(rs)

        data_chunk, data_file = _chunk_file(self._data_file_n, self.config.chunks_size)
        ep_chunk, ep_file = _chunk_file(self._episodes_file_n, self.config.chunks_size)
        row: dict[str, Any] = {
            "episode_index": episode_index,
            "tasks": [ep.task],
            "length": length,
            "data/chunk_index": data_chunk,
            "data/file_index": data_file,
            "dataset_from_index": first_index,
            "dataset_to_index": first_index + length,
        }
        video_chunk, video_file = _chunk_file(self._video_file_n, self.config.chunks_size)
        for cam, video in self._videos.items():
            key = video_key(cam)
            row[f"videos/{key}/chunk_index"] = video_chunk
            row[f"videos/{key}/file_index"] = video_file
            row[f"videos/{key}/from_timestamp"] = ep.video_from[cam] / self.config.fps
            row[f"videos/{key}/to_timestamp"] = video.frames / self.config.fps
        row["meta/episodes/chunk_index"] = ep_chunk
        row["meta/episodes/file_index"] = ep_file
        for key, st in ep_stats.items():
            for name, value in st.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).reshape(-1).tolist()
        row.update(meta)
        self._episodes.append(row)
        self._ep = None
        self._rotate_if_full()
        return episode_index

    def discard_episode(self) -> None:
        """Drop the episode in progress. Its frames are already encoded, so the video files are closed: the frames
        stay at the tail of a file no later episode points into (or the file is deleted if no episode uses it)."""
        self._require_episode()
        self._ep = None
        self._close_videos()

    def _require_episode(self) -> _EpisodeBuffer:
        if self._ep is None:
            raise RuntimeError("no episode in progress; call begin_episode() first")
        return self._ep

    # --- files -----------------------------------------------------------------------------------------------

    def _open_files(self) -> None:
        if self._data_writer is None:
            chunk, file = _chunk_file(self._data_file_n, self.config.chunks_size)
            self._data_path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_path, self._schema)
        if not self._videos:
            chunk, file = _chunk_file(self._video_file_n, self.config.chunks_size)
            for cam in self.config.cameras:
                path = self.root / VIDEO_PATH.format(video_key=video_key(cam), chunk_index=chunk, file_index=file)
                self._videos[cam] = Mp4Writer(path, self.config.fps, self.config.image_size, self.config.image_size,
                                              codec=self.config.codec, crf=self.config.crf, gop=self.config.gop)

    def _rotate_if_full(self) -> None:
        if self._data_path is not None and self._data_path.stat().st_size / 2**20 >= self.config.data_files_size_in_mb:
            self._close_data()
        if any(v.size_mb() >= self.config.video_files_size_in_mb for v in self._videos.values()):
            self._close_videos()

    def _close_data(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
            if self._data_episodes:
                self._data_file_n += 1
            else:  # nothing points into an empty file
                _remove_file(self._data_path, self.root)
            self._data_episodes = 0

    def _close_videos(self) -> None:
        if self._videos:
            for v in self._videos.values():
                v.close()
                if not self._video_episodes:
                    _remove_file(v.path, self.root)
            self._videos = {}
            if self._video_episodes:
                self._video_file_n += 1
            self._video_episodes = 0

    def close(self) -> None:
        """Finalize the open files and write ``meta/``. An episode still in progress is discarded."""
        if self._closed:
            return
        self._closed = True
        self._ep = None
        self._close_data()
        self._close_videos()
        if not self._episodes:
            return
        self._write_meta()

    def _write_meta(self) -> None:
        meta_dir = self.root / "meta"
        meta_dir.mkdir(parents=True, exist_ok=True)
        chunk, file = _chunk_file(self._episodes_file_n, self.config.chunks_size)
        path = self.root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        keys = list(dict.fromkeys(k for row in self._episodes for k in row))  # union, first-seen order
        pq.write_table(pa.table({k: [row.get(k) for row in self._episodes] for k in keys}), path)

        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        tasks_table = pa.table({"task_index": pa.array([i for _, i in tasks], type=pa.int64()),
                                "task": pa.array([t for t, _ in tasks], type=pa.string())})
        # pandas metadata makes "task" the DataFrame index on read, as LeRobot's load_tasks expects
        tasks_df = tasks_table.to_pandas().set_index("task")
        pq.write_table(pa.Table.from_pandas(tasks_df), self.root / TASKS_PATH)

        features = _features(self.config)
        stats = {}
        for key, rs in self._stats.items():
            shape = (3, 1, 1) if features[key]["dtype"] == "video" else tuple(features[key]["shape"])
            stats[key] = rs.as_dict(shape)
        total = self.num_episodes
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.config.robot_type,
            "total_episodes": total,
            "total_frames": self.num_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.config.chunks_size,
            "data_files_size_in_mb": self.config.data_files_size_in_mb,
            "video_files_size_in_mb": self.config.video_files_size_in_mb,
            "fps": self.config.fps,
            "splits": {"train": f"0:{total}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
        }
        _write_json_atomic(self.root / STATS_PATH, stats)
        _write_json_atomic(self.root / INFO_PATH, info)


def _remove_file(path: Path, root: Path) -> None:
    """Delete a file and the directories it leaves empty, up to (not including) ``root``."""
    path.unlink(missing_ok=True)
    parent = path.parent
    while parent != root and parent.is_dir() and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=4))
    os.replace(tmp, path)


def _read_episode_table(root: Path) -> pa.Table:
    paths = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not paths:
        raise FileNotFoundError(f"{root} has no episode metadata under meta/episodes/")
    tables = [pq.read_table(p) for p in paths]
    return pa.concat_tables(tables, promote_options="permissive").sort_by("episode_index")


def _stats_from_episode_rows(rows: list[dict[str, Any]], keys: list[str]) -> dict[str, _RunningStats]:
    """Rebuild dataset-level accumulators from per-episode stats (used when appending)."""
    out: dict[str, _RunningStats] = {}
    for key in keys:
        if f"stats/{key}/count" not in rows[0]:
            continue
        acc = _RunningStats()
        for r in rows:
            n = int(r[f"stats/{key}/count"][0])
            mean = np.asarray(r[f"stats/{key}/mean"], dtype=np.float64)
            std = np.asarray(r[f"stats/{key}/std"], dtype=np.float64)
            lo = np.asarray(r[f"stats/{key}/min"], dtype=np.float64)
            hi = np.asarray(r[f"stats/{key}/max"], dtype=np.float64)
            acc.add(np.stack([mean * n, (std**2 + mean**2) * n, lo, hi]), n)
        out[key] = acc
    return out


# --- reading -------------------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One recorded episode: every per-frame column as an array, plus video access."""

    dataset: LeRobotDataset
    index: int
    meta: dict[str, Any]
    columns: dict[str, np.ndarray]

    @property
    def length(self) -> int:
        return int(self.meta["length"])

    @property
    def task(self) -> str:
        return self.meta["tasks"][0]

    @property
    def state(self) -> np.ndarray:
        return self.columns["observation.state"]

    @property
    def action(self) -> np.ndarray:
        return self.columns["action"]

    @property
    def timestamp(self) -> np.ndarray:
        return self.columns["timestamp"]

    @property
    def anomaly(self) -> np.ndarray:
        """Ground-truth per-frame anomaly flags."""
        return self.columns["anomaly_gt"]

    @property
    def fault(self) -> np.ndarray:
        """Ground-truth per-frame fault kinds ("" where none)."""
        return self.columns["fault_gt"]

    def subtask(self, source: str = GT_SOURCE) -> np.ndarray:
        """Per-frame subtask strings from ``source`` ("gt" = twin truth, "auto" = annotation pipeline, ...)."""
        return self._column(subtask_columns(source)[0])

    def subtask_index(self, source: str = GT_SOURCE) -> np.ndarray:
        """Per-frame subtask indices into ``vocabulary.load().all_texts`` (-1 = none) from ``source``."""
        return self._column(subtask_columns(source)[1])

    def _column(self, name: str) -> np.ndarray:
        if name not in self.columns:
            raise KeyError(f"episode {self.index} has no column {name!r}; columns: {sorted(self.columns)}")
        return self.columns[name]

    def frames(self, camera: str) -> Iterator[np.ndarray]:
        """Decode this episode's frames of ``camera`` one by one (H x W x 3 uint8 RGB)."""
        return self.dataset.iter_frames(self.index, camera)

    def video(self, camera: str) -> np.ndarray:
        """All of this episode's frames of ``camera`` as a (T, H, W, 3) uint8 array."""
        return np.stack(list(self.frames(camera)))


class LeRobotDataset:
    """Reader of a LeRobot v3.0 dataset directory written by :class:`DatasetWriter` (or by LeRobot itself)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.exists():
            raise FileNotFoundError(f"{self.root} is not a LeRobot dataset ({INFO_PATH} missing)")
        self.info: dict[str, Any] = json.loads(info_path.read_text())
        if self.info.get("codebase_version") != CODEBASE_VERSION:
            raise ValueError(f"{self.root}: codebase_version {self.info.get('codebase_version')!r}, "
                             f"expected {CODEBASE_VERSION!r}")
        self.fps: int = self.info["fps"]
        self.episodes: list[dict[str, Any]] = _read_episode_table(self.root).to_pylist()
        tasks = pq.read_table(self.root / TASKS_PATH).to_pandas()
        self.tasks: dict[int, str] = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
        stats_path = self.root / STATS_PATH
        self.stats: dict[str, Any] = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        self._table_cache: tuple[Path, pa.Table] | None = None

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(k[len(IMAGE_KEY_PREFIX):] for k, f in self.info["features"].items() if f["dtype"] == "video")

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def __len__(self) -> int:
        return self.num_episodes

    def data_files(self) -> list[Path]:
        """Every data parquet file, in order (for ``datasets.load_dataset("parquet", data_files=...)``)."""
        return sorted((self.root / "data").glob("chunk-*/file-*.parquet"))

    def data_path(self, episode_index: int) -> Path:
        m = self._meta(episode_index)
        return self.root / self.info["data_path"].format(chunk_index=m["data/chunk_index"],
                                                          file_index=m["data/file_index"])

    def video_path(self, episode_index: int, camera: str) -> Path:
        m = self._meta(episode_index)
        key = video_key(camera)
        return self.root / self.info["video_path"].format(video_key=key, chunk_index=m[f"videos/{key}/chunk_index"],
                                                           file_index=m[f"videos/{key}/file_index"])

    def _meta(self, episode_index: int) -> dict[str, Any]:
        if not 0 <= episode_index < len(self.episodes):
            raise IndexError(f"episode {episode_index} out of range (dataset has {len(self.episodes)})")
        m = self.episodes[episode_index]
        if m["episode_index"] != episode_index:
            raise ValueError(f"{self.root}: episode metadata is not contiguous at {episode_index}")
        return m

    def _table(self, path: Path) -> pa.Table:
        if self._table_cache is None or self._table_cache[0] != path:
            self._table_cache = (path, pq.read_table(path))
        return self._table_cache[1]

    def episode(self, episode_index: int) -> Episode:
        """Load one episode's per-frame columns (videos are decoded lazily, see :meth:`Episode.frames`)."""
        meta = self._meta(episode_index)
        table = self._table(self.data_path(episode_index))
        mask = pc.equal(table.column("episode_index"), episode_index)
        rows = table.filter(mask)
        columns: dict[str, np.ndarray] = {}
        for name in rows.column_names:
            col = rows.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):
                columns[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
            elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
                columns[name] = np.asarray(col.to_pylist(), dtype=object)
            else:
                columns[name] = col.to_numpy(zero_copy_only=False)
        if len(columns["frame_index"]) != meta["length"]:
            raise ValueError(f"episode {episode_index}: {len(columns['frame_index'])} rows, "
                             f"metadata says {meta['length']}")
        return Episode(dataset=self, index=episode_index, meta=meta, columns=columns)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self.episodes)):
            yield self.episode(i)

    def iter_frames(self, episode_index: int, camera: str) -> Iterator[np.ndarray]:
        """Decode the frames of one episode from its camera's (multi-episode) mp4 file."""
        if camera not in self.cameras:
            raise KeyError(f"no camera {camera!r}; cameras: {list(self.cameras)}")
        meta = self._meta(episode_index)
        key = video_key(camera)
        start = round(meta[f"videos/{key}/from_timestamp"] * self.fps)
        stop = round(meta[f"videos/{key}/to_timestamp"] * self.fps)
        with av.open(str(self.video_path(episode_index, camera))) as container:
            stream = container.streams.video[0]
            stream.thread_count = 1
            to_pts = 1 / (self.fps * stream.time_base)  # pts units per frame
            if start > 0:
                container.seek(int(start * to_pts), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                n = round(frame.pts / to_pts)
                if n < start:
                    continue
                if n >= stop:
                    break
                yield frame.to_ndarray(format="rgb24")


# --- write-back of extra per-frame columns ---------------------------------------------------------------------


def write_frame_columns(root: str | Path, values: Mapping[str, Mapping[int, Sequence[Any] | np.ndarray]],
                        dtypes: Mapping[str, str]) -> None:
    """Add or replace per-frame columns in every data file of a dataset (e.g. an annotation pipeline's labels).

    ``values[column][episode_index]`` holds one value per frame of that episode; episodes not given get the dtype's
    fill value ("" / -1 / False / NaN). ``dtypes[column]`` is one of float32, float64, int64, bool, string.
    LeRobot's own columns and the ground-truth (``*_gt``) columns cannot be written. ``meta/info.json`` gains the
    features. Each data file is rewritten to a temporary file and renamed, so a crash leaves the old file whole.
    """
    root = Path(root)
    ds = LeRobotDataset(root)
    for name in values:
        if name in LEROBOT_COLUMNS or name in GT_COLUMNS or name.endswith("_gt"):
            raise ValueError(f"column {name!r} is reserved (LeRobot or ground truth) and cannot be written back")
        if dtypes.get(name) not in _ARROW_TYPES:
            raise ValueError(f"column {name!r}: dtype must be one of {sorted(_ARROW_TYPES)}, got {dtypes.get(name)!r}")
        for ep, seq in values[name].items():
            meta = ds._meta(ep)
            if len(seq) != meta["length"]:
                raise ValueError(f"column {name!r}, episode {ep}: {len(seq)} values for {meta['length']} frames")
    for path in ds.data_files():
        table = pq.read_table(path)
        episode_index = table.column("episode_index").to_numpy()
        frame_index = table.column("frame_index").to_numpy()
        for name, per_episode in values.items():
            dtype = dtypes[name]
            out = np.full(len(table), _FILL[dtype], dtype=object if dtype == "string" else dtype)
            for ep, seq in per_episode.items():
                rows = np.flatnonzero(episode_index == ep)
                if len(rows):
                    out[rows] = np.asarray(seq, dtype=out.dtype)[frame_index[rows]]
            array = pa.array(out.tolist() if dtype == "string" else out, type=_ARROW_TYPES[dtype])
            if name in table.column_names:
                table = table.set_column(table.column_names.index(name), name, array)
            else:
                table = table.append_column(name, array)
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    info = ds.info
    for name in values:
        info["features"][name] = {"dtype": dtypes[name], "shape": [1], "names": None}
    _write_json_atomic(root / INFO_PATH, info)


def write_subtask_labels(root: str | Path, source: str, labels: Mapping[int, Sequence[str]]) -> tuple[str, str]:
    """Write per-frame subtask strings from ``source`` (e.g. "auto") as ``subtask_<source>`` and
    ``subtask_index_<source>``, the same format as the ground-truth columns. Returns the two column names."""
    if source == GT_SOURCE:
        raise ValueError("ground-truth subtask columns are written by the recorder, not written back")
    text_col, index_col = subtask_columns(source)
    vocab = vocabulary.load()
    indices = {ep: [subtask_index(s, vocab) for s in seq] for ep, seq in labels.items()}
    write_frame_columns(root, {text_col: {ep: list(seq) for ep, seq in labels.items()}, index_col: indices},
                        {text_col: "string", index_col: "int64"})
    return text_col, index_col

