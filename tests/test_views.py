"""The shared camera-view plumbing: crops, resizing, tiling, and the errors for bad frames."""

import numpy as np
import pytest

from trisystem.views import CAMERAS, TABLE_CROPS, check_box, crop, parse_crop, tile_views


def _frames(h: int = 100, w: int = 100) -> dict[str, np.ndarray]:
    return {c: np.full((h, w, 3), 10 * (k + 1), np.uint8) for k, c in enumerate(CAMERAS)}


def test_crop_keeps_the_fractional_box():
    frame = np.arange(100 * 50 * 3, dtype=np.int64).reshape(100, 50, 3).astype(np.uint8)
    part = crop(frame, (0.25, 1.0, 0.2, 0.8))
    assert part.shape == (75, 30, 3)
    assert np.array_equal(part, frame[25:100, 10:40])


def test_tiling_is_in_camera_order_and_resized():
    tiled = tile_views(_frames(), size=32)
    assert tiled.shape == (32, 96, 3)
    assert [int(tiled[0, 32 * k, 0]) for k in range(3)] == [10, 20, 30]


def test_table_crop_drops_the_wall_of_the_top_camera():
    frames = _frames()
    frames["cam_high"][:36] = 0  # the far wall
    frames["cam_high"][36:] = 200  # the table
    tiled = tile_views(frames, size=16, crops=TABLE_CROPS)
    assert np.all(tiled[:, :16] == 200)


def test_bad_views_are_named():
    with pytest.raises(ValueError, match="cam_left_wrist"):
        tile_views({"cam_high": np.zeros((4, 4, 3), np.uint8)})
    with pytest.raises(ValueError, match="uint8"):
        tile_views({c: np.zeros((4, 4, 3), np.float32) for c in CAMERAS})
    with pytest.raises(ValueError, match="different heights"):
        tile_views({**_frames(), "cam_high": np.zeros((50, 100, 3), np.uint8)})
    for box in [(0.5, 0.5, 0, 1), (0, 1.2, 0, 1), (0, 1, 0)]:
        with pytest.raises(ValueError, match="crop box"):
            check_box(box)


def test_a_crop_given_as_text_is_parsed_or_refused_with_its_fault():
    assert parse_crop("cam_high=0.24,0.72,0.06,0.94") == ("cam_high", (0.24, 0.72, 0.06, 0.94))
    with pytest.raises(ValueError, match="CAMERA one of"):
        parse_crop("cam_top=0,1,0,1")
    with pytest.raises(ValueError, match="four numbers"):
        parse_crop("cam_high=0,one,0,1")
    with pytest.raises(ValueError, match="crop box"):
        parse_crop("cam_high=0.5,0.3,0,1")
