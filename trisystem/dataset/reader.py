"""Reading a LeRobot v3.0 dataset: ``LeRobotDataset`` (one directory, written by ``DatasetWriter`` or by LeRobot)
and ``DatasetUnion`` (several read as one, episodes numbered in order), which every trainer uses."""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from trisystem.dataset import recording
from trisystem.dataset.alignment import TOLERANCE, align_intervals, flag_runs, interval_flags
from trisystem.dataset.columns import (
    CODEBASE_VERSION,
    GT_SOURCE,
    IMAGE_KEY_PREFIX,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    read_episode_table,
    subtask_columns,
    video_key,
)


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

    def accidents(self, source: str = GT_SOURCE) -> list[tuple[int, int]]:
        """[start, end) of each attempt that ended in an accident: the twin's attempt records (metadata
        ``segments/start``, ``segments/end`` whose ``segments/outcome`` is "anomaly") where the recording has them,
        since two accidents in a row (a push, then a failed righting) are one run of anomaly flags; else the flags'
        runs. For labels of another ``source`` than the twin's, moved onto their boundaries (``align_intervals``)."""
        starts, ends = self.meta.get("segments/start"), self.meta.get("segments/end")
        outcomes = self.meta.get("segments/outcome")
        if starts and ends and outcomes:
            found = [(int(s), int(e)) for s, e, o in zip(starts, ends, outcomes, strict=True) if o == "anomaly"]
        else:
            found = flag_runs(self.anomaly)
        if source == GT_SOURCE:
            return found
        return align_intervals([str(x) for x in self.subtask(source)], found, TOLERANCE)

    def accident_flags(self, source: str = GT_SOURCE) -> np.ndarray:
        """Per-frame anomaly flags that go with ``source``'s labels: the twin's as recorded, else ``accidents``'."""
        if source == GT_SOURCE:
            return np.asarray(self.anomaly, dtype=bool)
        return interval_flags(self.accidents(source), self.length)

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
    """Reader of a LeRobot v3.0 dataset directory written by :class:`DatasetWriter` (or by LeRobot itself).

    ``interrupted``: the episode a writer was recording when it died (its partial frames are not in the dataset, the
    episodes before it are), announced with an ``InterruptedRecordingWarning``; None after a clean recording.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        self.interrupted: recording.Recording | None = recording.interrupted(self.root)
        if not info_path.exists():
            why = f": {self.interrupted.describe()}" if self.interrupted is not None else ""
            raise FileNotFoundError(f"{self.root} is not a LeRobot dataset ({INFO_PATH} missing){why}")
        if self.interrupted is not None:
            warnings.warn(f"{self.root}: {self.interrupted.describe()}", recording.InterruptedRecordingWarning,
                          stacklevel=2)
        self.info: dict[str, Any] = json.loads(info_path.read_text())
        if self.info.get("codebase_version") != CODEBASE_VERSION:
            raise ValueError(f"{self.root}: codebase_version {self.info.get('codebase_version')!r}, "
                             f"expected {CODEBASE_VERSION!r}")
        self.fps: int = self.info["fps"]
        self.episodes: list[dict[str, Any]] = read_episode_table(self.root).to_pylist()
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


class DatasetUnion:
    """Several recorded datasets read as one, episodes numbered in order (what every trainer reads)."""

    def __init__(self, roots: Sequence[str | Path]) -> None:
        if not roots:
            raise ValueError("no dataset given")
        self.parts = [LeRobotDataset(r) for r in roots]
        self.root = Path(roots[0])
        self.roots = [p.root for p in self.parts]
        cams = {p.cameras for p in self.parts}
        if len(cams) != 1:
            raise ValueError(f"datasets disagree on cameras: {sorted(cams)}")
        self.cameras: tuple[str, ...] = self.parts[0].cameras
        self._index = [(k, i) for k, p in enumerate(self.parts) for i in range(p.num_episodes)]
        # The episodes being recorded when a writer died, by dataset (their partial frames are not in it).
        self.interrupted: dict[Path, recording.Recording] = {
            p.root: p.interrupted for p in self.parts if p.interrupted is not None}

    @property
    def num_episodes(self) -> int:
        return len(self._index)

    def _where(self, episode_index: int) -> tuple[LeRobotDataset, int]:
        if not 0 <= episode_index < len(self._index):
            raise IndexError(f"episode {episode_index} out of range ({len(self._index)} episodes)")
        k, i = self._index[episode_index]
        return self.parts[k], i

    def episode(self, episode_index: int) -> Any:
        ds, i = self._where(episode_index)
        return ds.episode(i)

    def iter_frames(self, episode_index: int, camera: str) -> Iterator[np.ndarray]:
        ds, i = self._where(episode_index)
        return ds.iter_frames(i, camera)

    def key(self) -> str:
        return "|".join(str(r.resolve()) for r in self.roots)


def open_dataset(roots: str | Path | Sequence[str | Path]) -> DatasetUnion:
    """The recorded dataset(s) at ``roots``; ``FileNotFoundError`` naming a path that is not one."""
    return DatasetUnion([roots] if isinstance(roots, (str, Path)) else list(roots))
