"""The LeRobot v3.0 layout as this project writes it: file paths, column names and types, features, and the
recording config. Writer and reader share these, so a dataset written by one version opens with the next."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from trisystem import vocabulary
from trisystem.video import pick_video_codec

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
IMAGE_KEY_PREFIX = "observation.images."
# LeRobot's key for a simulator's state of the world (object poses): training targets only, never a policy input.
ENVIRONMENT_KEY = "observation.environment_state"

GT_SOURCE = "gt"
# Columns every frame carries; the write-back API refuses to touch them.
LEROBOT_COLUMNS = ("observation.state", ENVIRONMENT_KEY, "action", "timestamp", "frame_index", "episode_index", "index",
                   "task_index")
GT_COLUMNS = ("subtask_gt", "subtask_index_gt", "anomaly_gt", "fault_gt")
NO_SUBTASK_INDEX = -1
# Fault kinds (``fault_gt``) that are accidents: the Critic's ``<aci>`` must catch them. The others (hesitation,
# jitter) are noise the policy should ride through.
ACCIDENT_FAULTS = ("missed_grasp", "drop", "push", "knocked_over")
# The accidents that leave an object lying (Fallen's push, an arm's knock): on a recording with late righting
# (``twin collect --late-right``) their frames may run on to the completion of the subtask beside them.
KNOCK_FAULTS = ("push", "knocked_over")
# The frames a learned policy drove before the expert took over (``robot_agent.twin.takeover``): not the expert's
# skill, so no trainer imitates them.
POLICY_FAULT = "policy"
# Frames where the expert parked both arms at home after a completion, before the next subtask (the state a
# stagnation reset leaves on a robot): labelled with the next subtask, for the Brain; no trainer imitates them.
PARK_FAULT = "park"

ARROW_TYPES: dict[str, pa.DataType] = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
FILL: dict[str, Any] = {"float32": float("nan"), "float64": float("nan"), "int64": -1, "bool": False, "string": ""}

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
    environment_names: tuple[str, ...] = ()  # the ``ENVIRONMENT_KEY`` column's entries; none: no such column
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


def chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    return n // chunks_size, n % chunks_size



def frame_schema(joint_count: int, environment_count: int = 0) -> pa.Schema:
    vec = pa.list_(pa.float32(), joint_count)
    environment = [(ENVIRONMENT_KEY, pa.list_(pa.float32(), environment_count))] if environment_count else []
    return pa.schema([
        ("observation.state", vec),
        *environment,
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


def feature_spec(config: DatasetConfig) -> dict[str, dict[str, Any]]:
    names = list(config.joint_names)
    n = len(names)
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [n], "names": names},
        "action": {"dtype": "float32", "shape": [n], "names": names},
    }
    if config.environment_names:
        feats[ENVIRONMENT_KEY] = {"dtype": "float32", "shape": [len(config.environment_names)],
                                  "names": list(config.environment_names)}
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


def remove_file(path: Path, root: Path) -> None:
    """Delete a file and the directories it leaves empty, up to (not including) ``root``."""
    path.unlink(missing_ok=True)
    parent = path.parent
    while parent != root and parent.is_dir() and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent


def write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=4))
    os.replace(tmp, path)


def write_table_atomic(table: pa.Table, path: Path) -> None:
    """Write a parquet file under a temporary name and rename it: a crash leaves the old file or the new one."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def read_episode_table(root: Path) -> pa.Table:
    paths = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not paths:
        raise FileNotFoundError(f"{root} has no episode metadata under meta/episodes/")
    tables = [pq.read_table(p) for p in paths]
    return pa.concat_tables(tables, promote_options="permissive").sort_by("episode_index")
