"""Per-frame columns added to a recorded dataset after the fact (the annotation pipeline's subtask labels), and
their removal before more episodes are appended (the new data files could not hold them)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from trisystem import vocabulary
from trisystem.dataset.columns import (
    ARROW_TYPES,
    ENVIRONMENT_KEY,
    FILL,
    GT_COLUMNS,
    GT_SOURCE,
    INFO_PATH,
    LEROBOT_COLUMNS,
    DatasetConfig,
    feature_spec,
    subtask_columns,
    subtask_index,
    write_json_atomic,
)
from trisystem.dataset.reader import LeRobotDataset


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
        if dtypes.get(name) not in ARROW_TYPES:
            raise ValueError(f"column {name!r}: dtype must be one of {sorted(ARROW_TYPES)}, got {dtypes.get(name)!r}")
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
            out = np.full(len(table), FILL[dtype], dtype=object if dtype == "string" else dtype)
            for ep, seq in per_episode.items():
                rows = np.flatnonzero(episode_index == ep)
                if len(rows):
                    out[rows] = np.asarray(seq, dtype=out.dtype)[frame_index[rows]]
            array = pa.array(out.tolist() if dtype == "string" else out, type=ARROW_TYPES[dtype])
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
    write_json_atomic(root / INFO_PATH, info)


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


def written_back(root: str | Path) -> list[str]:
    """The columns written back into a dataset after recording (labels of a pipeline), by name."""
    ds = LeRobotDataset(root)
    recorded = set(feature_spec(DatasetConfig(cameras=ds.cameras))) | {ENVIRONMENT_KEY}
    return sorted(n for n in ds.info["features"] if n not in recorded)


def drop_columns(root: str | Path, names: Sequence[str]) -> None:
    """Remove written-back columns from every data file and from ``meta/info.json`` (each file rewritten to a
    temporary file and renamed); the recorded columns cannot be dropped."""
    root = Path(root)
    ds = LeRobotDataset(root)
    for name in names:
        if name in LEROBOT_COLUMNS or name in GT_COLUMNS or name.endswith("_gt"):
            raise ValueError(f"column {name!r} is recorded, not written back, and cannot be dropped")
    for path in ds.data_files():
        table = pq.read_table(path)
        kept = table.drop_columns([n for n in names if n in table.column_names])
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(kept, tmp)
        os.replace(tmp, path)
    info = ds.info
    for name in names:
        info["features"].pop(name, None)
    write_json_atomic(root / INFO_PATH, info)
