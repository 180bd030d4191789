"""The robot's camera views and how models see them: one fixed camera order, optional crops, one tiled image.

Every model here (the Critic, the annotation retrieval backends) takes the three cameras as one image, the views
side by side in ``CAMERAS`` order, because most VLM processors take one image per prompt. A *crop* keeps a
fractional box of a view before it is resized: the ALOHA top camera looks over the table with its upper ~36% on
the far wall (black in the twin), which a crop gives back to the table at no cost.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")

Box = tuple[float, float, float, float]  # (top, bottom, left, right) as fractions of the frame's height and width

# The table region of the top camera (rows 36%..100%); the wrist cameras see only the workspace already.
TABLE_CROPS: dict[str, Box] = {"cam_high": (0.36, 1.0, 0.0, 1.0)}


def check_box(box: Sequence[float]) -> Box:
    """``box`` as a ``Box``; ``ValueError`` unless it is 0 <= top < bottom <= 1 and 0 <= left < right <= 1."""
    if len(box) != 4:
        raise ValueError(f"a crop box is (top, bottom, left, right), got {tuple(box)}")
    top, bottom, left, right = (float(x) for x in box)
    if not (0.0 <= top < bottom <= 1.0 and 0.0 <= left < right <= 1.0):
        raise ValueError(f"crop box {tuple(box)} must have 0 <= top < bottom <= 1 and 0 <= left < right <= 1")
    return top, bottom, left, right


def parse_crop(text: str) -> tuple[str, Box]:
    """``CAMERA=TOP,BOTTOM,LEFT,RIGHT`` (fractions) as (camera, box); ``ValueError`` naming what is wrong."""
    camera, sep, rest = text.partition("=")
    if not sep or camera not in CAMERAS:
        raise ValueError(f"a crop is CAMERA=TOP,BOTTOM,LEFT,RIGHT with CAMERA one of {list(CAMERAS)}, got {text!r}")
    try:
        values = [float(x) for x in rest.split(",")]
    except ValueError:
        raise ValueError(f"crop {text!r}: the box must be four numbers, got {rest!r}") from None
    return camera, check_box(values)


def crop(frame: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """The part of an H x W x C frame inside the fractional ``box`` (at least one pixel each way)."""
    top, bottom, left, right = check_box(box)
    h, w = frame.shape[:2]
    r0, c0 = min(int(round(top * h)), h - 1), min(int(round(left * w)), w - 1)
    return frame[r0:max(r0 + 1, int(round(bottom * h))), c0:max(c0 + 1, int(round(right * w)))]


def tile_views(views: Mapping[str, np.ndarray], cameras: Sequence[str] = CAMERAS, size: int | None = None,
               crops: Mapping[str, Sequence[float]] | None = None) -> np.ndarray:
    """The ``cameras`` of ``views`` (HxWx3 uint8 each) cropped by ``crops``, resized to ``size``² (area filter;
    ``None`` keeps them as they are, then they must share a height), side by side in one image."""
    missing = [c for c in cameras if c not in views]
    if missing:
        raise ValueError(f"views lack camera(s) {missing}; have {sorted(views)}")
    crops = crops or {}
    out = []
    for c in cameras:
        v = views[c]
        if v.ndim != 3 or v.shape[2] != 3 or v.dtype != np.uint8:
            raise ValueError(f"camera {c} frame must be HxWx3 uint8, got {v.shape} {v.dtype}")
        if c in crops:
            v = crop(v, crops[c])
        if size is not None and v.shape[:2] != (size, size):
            v = cv2.resize(v, (size, size), interpolation=cv2.INTER_AREA)
        out.append(v)
    heights = {v.shape[0] for v in out}
    if len(heights) != 1:
        raise ValueError(f"views of different heights {sorted(heights)} cannot be tiled; give a size")
    return np.concatenate(out, axis=1)
