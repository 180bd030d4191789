"""``DatasetWriter``: episodes into a LeRobot v3.0 dataset directory, video frames streamed to the encoders as they
arrive so that memory stays flat over a long collection; only an episode's low-dimensional rows wait for its end.

Every episode is in the metadata as soon as it ends: it is written to its own data and video files and the metadata
is committed (each file replaced atomically), and ``close`` packs the episodes into shared files
(``trisystem.dataset.pack``). A writer killed at any moment, even with SIGKILL, leaves a dataset that opens with
every finished episode; the episode it was recording is dropped, and said so (``trisystem.dataset.recording``).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from trisystem import vocabulary
from trisystem.dataset import pack, recording
from trisystem.dataset.columns import (
    CODEBASE_VERSION,
    DATA_PATH,
    ENVIRONMENT_KEY,
    EPISODES_PATH,
    IMAGE_KEY_PREFIX,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    DatasetConfig,
    chunk_file,
    feature_spec,
    frame_schema,
    read_episode_table,
    remove_file,
    subtask_index,
    video_key,
    write_json_atomic,
    write_table_atomic,
)
from trisystem.dataset.stats import ImageStats, RunningStats, stats_from_episode_rows
from trisystem.video import Mp4Writer


@dataclass
class _EpisodeBuffer:
    task: str
    states: list[np.ndarray] = field(default_factory=list)
    environment: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    subtasks: list[str] = field(default_factory=list)
    anomalies: list[bool] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    image_stats: dict[str, ImageStats] = field(default_factory=dict)


class DatasetWriter:
    """Writes episodes into a LeRobot v3.0 dataset directory, streaming video frames as they come.

    Use as a context manager, or call :meth:`close` (it finalizes the mp4 files and writes the metadata)::

        with DatasetWriter(root, config) as w:
            w.begin_episode(task=vocab.instruction)
            for ...: w.add_frame(state, action, images, subtask=..., anomaly=..., fault=..., environment=...)
            w.end_episode(scenario="ordered", seed=0, success=True)

    ``append=True`` adds episodes to an existing dataset (new data/video/episode files; existing files untouched).
    One writer at a time: a dataset another live writer records into is a ``RuntimeError``. What a writer that died
    left behind (the files of its partial episode) is deleted, with an ``InterruptedRecordingWarning``.
    """

    def __init__(self, root: str | Path, config: DatasetConfig | None = None, append: bool = False) -> None:
        self.root = Path(root)
        self._vocab = vocabulary.load()
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._stats: dict[str, RunningStats] = {}
        self._ep: _EpisodeBuffer | None = None
        self._closed = False
        marked = recording.current(self.root)
        if marked is not None and marked.live:
            raise RuntimeError(f"{self.root} is being recorded by another writer (pid {marked.pid} on {marked.host}); "
                               f"if none runs there, delete {recording.MARK_PATH}")
        existing = (self.root / INFO_PATH).exists()
        if existing and not append:
            raise FileExistsError(f"{self.root} already holds a dataset; pass append=True to add episodes")
        if existing:
            rows = self._load_existing(config)
        else:
            rows = []
            self.config = config or DatasetConfig()
            self._prior_episodes = 0
            self._prior_frames = 0
            self._data_file_n = 0
            self._video_file_n = 0
            self._episodes_file_n = 0
        if existing or marked is not None:
            self._drop_leftovers(rows, marked)
        if not existing and self.root.exists() and any(self.root.iterdir()):
            raise FileExistsError(f"{self.root} is not empty and holds no dataset ({INFO_PATH} missing)")
        self._schema = frame_schema(len(self.config.joint_names), len(self.config.environment_names))
        self._videos: dict[str, Mp4Writer] = {}  # the open episode's video files

    # --- lifecycle -------------------------------------------------------------------------------------------

    def _load_existing(self, config: DatasetConfig | None) -> list[dict[str, Any]]:
        info = json.loads((self.root / INFO_PATH).read_text())
        if info.get("codebase_version") != CODEBASE_VERSION:
            raise ValueError(f"cannot append to a {info.get('codebase_version')} dataset, only {CODEBASE_VERSION}")
        cams = tuple(k[len(IMAGE_KEY_PREFIX):] for k, f in info["features"].items() if f["dtype"] == "video")
        first_video = info["features"][video_key(cams[0])]
        existing = DatasetConfig(
            fps=info["fps"], cameras=cams, image_size=first_video["shape"][0],
            joint_names=tuple(info["features"]["observation.state"]["names"]),
            environment_names=tuple(info["features"].get(ENVIRONMENT_KEY, {}).get("names", ())),
            robot_type=info["robot_type"],
            chunks_size=info["chunks_size"], data_files_size_in_mb=info["data_files_size_in_mb"],
            video_files_size_in_mb=info["video_files_size_in_mb"],
        )
        if config is not None and (config.fps, config.cameras, config.image_size, config.joint_names,
                                   config.environment_names) != (
                existing.fps, existing.cameras, existing.image_size, existing.joint_names, existing.environment_names):
            raise ValueError("appending needs the same fps, cameras, image size, joints and environment state as the "
                             "existing dataset")
        self.config = config or existing
        extra = sorted(set(info["features"]) - set(feature_spec(self.config)))
        if extra:
            raise ValueError(f"cannot append to a dataset with written-back columns {extra}: new data files would "
                             "lack them; append first, then write the columns back")
        tasks = pq.read_table(self.root / TASKS_PATH).to_pandas()
        self._tasks = {str(t): int(i) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
        meta = read_episode_table(self.root)
        self._prior_episodes = meta.num_rows
        self._prior_frames = int(sum(meta.column("length").to_pylist()))
        rows = meta.to_pylist()
        self._data_file_n = 1 + max(r["data/chunk_index"] * self.config.chunks_size + r["data/file_index"]
                                    for r in rows)
        self._video_file_n = 1 + max(r[f"videos/{video_key(c)}/chunk_index"] * self.config.chunks_size
                                     + r[f"videos/{video_key(c)}/file_index"] for r in rows for c in cams)
        self._episodes_file_n = 1 + max(r["meta/episodes/chunk_index"] * self.config.chunks_size
                                        + r["meta/episodes/file_index"] for r in rows)
        self._stats = stats_from_episode_rows(rows, list(feature_spec(self.config)))
        return rows

    def _drop_leftovers(self, rows: list[dict[str, Any]], marked: recording.Recording | None) -> None:
        """Delete the files no episode points to (the partial episode of a writer that died, or its unfinished
        packing) and the mark it left, saying so."""
        stale = pack.unreferenced_files(self.root, rows, self.config)
        for path in stale:
            remove_file(path, self.root)
        for top in ("data", "videos"):  # and the folders of files an encoder had not yet begun
            for folder in sorted((self.root / top).glob("**/"), key=lambda p: len(p.parts), reverse=True):
                if not any(folder.iterdir()):
                    folder.rmdir()
        if marked is not None:
            recording.unmark(self.root)
            warnings.warn(f"{self.root}: {marked.describe()}; deleted {len(stale)} files of it",
                          recording.InterruptedRecordingWarning, stacklevel=3)
        elif stale:
            warnings.warn(f"{self.root}: deleted {len(stale)} files no episode points to (an interrupted writer's)",
                          recording.InterruptedRecordingWarning, stacklevel=3)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()  # an episode cut short by an error is not recorded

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
        recording.mark(self.root, self.num_episodes)  # before any of its files exists
        self._ep = _EpisodeBuffer(task=task, image_stats={c: ImageStats() for c in self.config.cameras})
        n = self._video_file_n + len(self._episodes)
        self._videos = {cam: Mp4Writer(pack.video_path(self.root, cam, n, self.config), self.config.fps,
                                       self.config.image_size, self.config.image_size, codec=self.config.codec,
                                       crf=self.config.crf, gop=self.config.gop) for cam in self.config.cameras}
        return self.num_episodes

    def add_frame(self, state: np.ndarray, action: np.ndarray, images: Mapping[str, np.ndarray],
                  timestamp: float | None = None, subtask: str = "", anomaly: bool = False, fault: str = "",
                  environment: np.ndarray | None = None) -> None:
        """Record one control period: the observed state, the action applied, every camera's frame, ground truth.

        ``timestamp`` defaults to ``frame_index / fps``. Frames are encoded right away. ``environment`` is the
        simulator's state of the world, one value per ``config.environment_names``; required when they are set.
        """
        ep = self._require_episode()
        n = len(self.config.joint_names)
        state = np.asarray(state, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        if state.shape != (n,) or action.shape != (n,):
            raise ValueError(f"state and action must have shape ({n},), got {state.shape} and {action.shape}")
        m = len(self.config.environment_names)
        if m and (environment is None or np.shape(environment) != (m,)):
            raise ValueError(f"environment must have shape ({m},) (config.environment_names), got "
                             f"{None if environment is None else np.shape(environment)}")
        if not m and environment is not None:
            raise ValueError("environment given, but the dataset's config names no environment_names")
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
        if m:
            ep.environment.append(np.asarray(environment, dtype=np.float32))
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
        if ep.environment:
            columns[ENVIRONMENT_KEY] = np.stack(ep.environment)
        table = pa.table({
            **{k: (pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) if v.ndim == 2
                   else pa.array(v)) for k, v in columns.items()},
            "subtask_gt": pa.array(ep.subtasks, type=pa.string()),
            "subtask_index_gt": pa.array([subtask_index(s, self._vocab) for s in ep.subtasks], type=pa.int64()),
            "anomaly_gt": pa.array(ep.anomalies, type=pa.bool_()),
            "fault_gt": pa.array(ep.faults, type=pa.string()),
        }, schema=self._schema)
        segment = len(self._episodes)  # this session's episode number: its files' numbers until close packs them
        data_path = pack.data_path(self.root, self._data_file_n + segment, self.config)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data_path)
        for video in self._videos.values():
            video.close()
        self._videos = {}

        ep_stats: dict[str, dict[str, list]] = {}
        for key, values in columns.items():
            rs = RunningStats()
            rs.add_rows(values)
            shape = (values.shape[1],) if values.ndim == 2 else (1,)
            ep_stats[key] = rs.as_dict(shape)
            self._stats.setdefault(key, RunningStats()).merge(rs)
        for cam, rs in ep.image_stats.items():
            ep_stats[video_key(cam)] = rs.as_dict((3, 1, 1))
            self._stats.setdefault(video_key(cam), RunningStats()).merge(rs)

        ep_chunk, ep_file = chunk_file(self._episodes_file_n, self.config.chunks_size)
        row: dict[str, Any] = {
            "episode_index": episode_index,
            "tasks": [ep.task],
            "length": length,
            "dataset_from_index": first_index,
            "dataset_to_index": first_index + length,
        }
        pack.point_data(row, self._data_file_n + segment, self.config)
        pack.point_videos(row, self._video_file_n + segment, 0, self.config)
        row["meta/episodes/chunk_index"] = ep_chunk
        row["meta/episodes/file_index"] = ep_file
        for key, st in ep_stats.items():
            for name, value in st.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).reshape(-1).tolist()
        row.update(meta)
        self._episodes.append(row)
        self._ep = None
        self._write_meta()
        recording.unmark(self.root)
        return episode_index

    def discard_episode(self) -> None:
        """Drop the episode in progress and delete its video files."""
        self._require_episode()
        self._ep = None
        for video in self._videos.values():
            video.close()
            remove_file(video.path, self.root)
        self._videos = {}
        recording.unmark(self.root)

    def _require_episode(self) -> _EpisodeBuffer:
        if self._ep is None:
            raise RuntimeError("no episode in progress; call begin_episode() first")
        return self._ep

    def close(self) -> None:
        """Discard an episode still in progress and pack this writer's episodes into shared files."""
        if self._closed:
            return
        if self._ep is not None:
            self.discard_episode()
        self._closed = True
        if self._episodes:
            pack.pack(self.root, self._episodes, self._data_file_n, self._video_file_n, self.config, self._write_meta)

    def _write_meta(self) -> None:
        meta_dir = self.root / "meta"
        meta_dir.mkdir(parents=True, exist_ok=True)
        chunk, file = chunk_file(self._episodes_file_n, self.config.chunks_size)
        path = self.root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        keys = list(dict.fromkeys(k for row in self._episodes for k in row))  # union, first-seen order
        write_table_atomic(pa.table({k: [row.get(k) for row in self._episodes] for k in keys}), path)

        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        tasks_table = pa.table({"task_index": pa.array([i for _, i in tasks], type=pa.int64()),
                                "task": pa.array([t for t, _ in tasks], type=pa.string())})
        # pandas metadata makes "task" the DataFrame index on read, as LeRobot's load_tasks expects
        tasks_df = tasks_table.to_pandas().set_index("task")
        write_table_atomic(pa.Table.from_pandas(tasks_df), self.root / TASKS_PATH)

        features = feature_spec(self.config)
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
        write_json_atomic(self.root / STATS_PATH, stats)
        write_json_atomic(self.root / INFO_PATH, info)
