"""Camera frames to model input, for training and evaluation: a recorded episode's frames decoded camera by camera
in lockstep and tiled by the recipe, a memory-mapped cache of the tiles a trainer needs (so that epochs and resumed
runs do not decode video again), and the photometric augmentation every trainer applies."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trisystem.dataset.reader import DatasetUnion
from trisystem.views import CAMERAS, Box, tile_views


@dataclass(frozen=True)
class ViewSpec:
    """How a model sees the cameras: each one cropped (``crops``, kept before resizing), resized to ``view_size``²
    and tiled side by side in ``cameras`` order into one uint8 RGB image of ``image_shape``."""

    view_size: int = 64
    cameras: tuple[str, ...] = CAMERAS
    crops: dict[str, Box] = field(default_factory=dict)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of the tiled input image."""
        return self.view_size, self.view_size * len(self.cameras)

    def tile(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """The camera frames cropped, resized and tiled into one uint8 RGB image of ``image_shape``."""
        return tile_views(images, self.cameras, self.view_size, self.crops)


def _decoded(ds: DatasetUnion, index: int, recipe: ViewSpec) -> Iterator[tuple[np.ndarray, ...]]:
    """The episode's frames, each camera decoded in lockstep, in ``recipe.cameras`` order."""
    missing = [c for c in recipe.cameras if c not in ds.cameras]
    if missing:
        raise ValueError(f"dataset {ds.root} lacks camera(s) {missing}; has {list(ds.cameras)}")
    yield from zip(*(ds.iter_frames(index, c) for c in recipe.cameras), strict=True)


def episode_tiles(ds: DatasetUnion, index: int, recipe: ViewSpec) -> Iterator[np.ndarray]:
    """The episode's frames, each camera decoded in lockstep, cropped and tiled for the model."""
    for views in _decoded(ds, index, recipe):
        yield recipe.tile(dict(zip(recipe.cameras, views, strict=True)))


def cached_tiles(ds: DatasetUnion, frames: Sequence[tuple[int, int]], recipe: ViewSpec, cache_dir: Path,
                 progress: bool = True) -> np.ndarray:
    """The tiles of ``frames`` ((episode, frame) pairs, sorted) as a read-only memory map, row i for frames[i].

    The cache file is keyed by the datasets, the frames and the recipe's views, and reused when it exists."""
    inputs = [ds.key(), [list(f) for f in frames], list(recipe.cameras), recipe.view_size,
              sorted(recipe.crops.items())]
    key = hashlib.sha256(json.dumps(inputs).encode()).hexdigest()
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"tiles-{key[:16]}.npy"
    shape = (len(frames), *recipe.image_shape, 3)
    if not (path.exists() and np.load(path, mmap_mode="r").shape == shape):
        tmp = path.with_suffix(".tmp.npy")
        arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
        wanted: dict[int, dict[int, int]] = {}
        for row, (e, f) in enumerate(frames):
            wanted.setdefault(e, {})[f] = row
        it = wanted.items()
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(wanted), desc="decoding episodes", unit="ep")
        for e, rows in it:
            # decoding is sequential, tiling is not: only the wanted frames are tiled (half the time), and
            # decoding stops after the last of them
            last = max(rows)
            for f, views in enumerate(_decoded(ds, e, recipe)):
                if f in rows:
                    arr[rows[f]] = recipe.tile(dict(zip(recipe.cameras, views, strict=True)))
                if f == last:
                    break
        arr.flush()
        del arr
        tmp.rename(path)
    return np.load(path, mmap_mode="r")


def random_shift(tiles: np.ndarray, view_size: int, max_px: int, rng: np.random.Generator) -> np.ndarray:
    """Each view of each tile (N, V, n*V, 3) moved by up to ``max_px`` pixels each way, its edges replicated, each
    sample and view by its own draw: the demonstrations' few hundred layouts seen at more image positions."""
    if max_px <= 0:
        return tiles
    n, v, width, c = tiles.shape
    k = width // view_size
    views = tiles.reshape(n, v, k, view_size, c)
    padded = np.pad(views, ((0, 0), (max_px, max_px), (0, 0), (max_px, max_px), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * max_px + 1, size=(2, n, k))
    out = np.empty_like(views)
    for i in range(n):
        for j in range(k):
            out[i, :, j] = padded[i, dy[i, j]:dy[i, j] + v, j, dx[i, j]:dx[i, j] + view_size]
    return out.reshape(tiles.shape)


def augment(tiles: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-image brightness/contrast jitter (±10 %): rendering and lighting vary, geometry does not."""
    x = tiles.astype(np.float32)
    gain = rng.uniform(0.9, 1.1, size=(len(x), 1, 1, 1)).astype(np.float32)
    bias = rng.uniform(-10, 10, size=(len(x), 1, 1, 1)).astype(np.float32)
    return np.clip(x * gain + bias, 0, 255).astype(np.uint8)
