"""Per-feature statistics (min, max, mean, std, count) accumulated over frames, in LeRobot's ``stats.json`` form."""

from __future__ import annotations

from typing import Any

import numpy as np


class RunningStats:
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

    def merge(self, other: RunningStats) -> None:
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


class ImageStats(RunningStats):
    """Per-channel statistics of frames scaled to [0, 1], LeRobot's image-stat convention (shape (3, 1, 1))."""

    def add_image(self, img: np.ndarray) -> None:
        px = img.reshape(-1, 3).astype(np.float64) / 255.0
        self.add(np.stack([px.sum(0), (px**2).sum(0), px.min(0), px.max(0)]), len(px))


def stats_from_episode_rows(rows: list[dict[str, Any]], keys: list[str]) -> dict[str, RunningStats]:
    """Rebuild dataset-level accumulators from per-episode stats (used when appending)."""
    out: dict[str, RunningStats] = {}
    for key in keys:
        if f"stats/{key}/count" not in rows[0]:
            continue
        acc = RunningStats()
        for r in rows:
            n = int(r[f"stats/{key}/count"][0])
            mean = np.asarray(r[f"stats/{key}/mean"], dtype=np.float64)
            std = np.asarray(r[f"stats/{key}/std"], dtype=np.float64)
            lo = np.asarray(r[f"stats/{key}/min"], dtype=np.float64)
            hi = np.asarray(r[f"stats/{key}/max"], dtype=np.float64)
            acc.add(np.stack([mean * n, (std**2 + mean**2) * n, lo, hi]), n)
        out[key] = acc
    return out
