"""The one mp4 writer of the project (datasets, rendered episodes, run videos): RGB frames in, H.264 out.

Frames are encoded as they arrive, so memory stays flat however long the video.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np


def pick_video_codec() -> str:
    """The best H.264 encoder the installed PyAV wheel carries (``libx264``, else ``h264``), else ``mpeg4``."""
    for name in ("libx264", "h264", "mpeg4"):
        if name in av.codecs_available:
            try:
                av.codec.Codec(name, "w")
            except (av.codec.codec.UnknownCodecError, ValueError):
                continue
            return name
    raise RuntimeError("PyAV has no usable video encoder (tried libx264, h264, mpeg4)")


class Mp4Writer:
    """One video stream of ``width`` x ``height`` RGB frames at ``fps``. Odd sizes are cropped to even ones
    (yuv420p needs them)."""

    def __init__(self, path: str | Path, fps: int, width: int, height: int, *, codec: str | None = None,
                 crf: int = 20, gop: int | None = None) -> None:
        if fps <= 0 or width <= 1 or height <= 1:
            raise ValueError(f"bad video geometry: {width}x{height} at {fps} fps")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self.codec = codec or pick_video_codec()
        self._container = av.open(str(self.path), mode="w")
        stream = self._container.add_stream(self.codec, rate=fps)
        stream.width, stream.height = width - width % 2, height - height % 2
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        stream.codec_context.thread_count = 1  # the machine is shared; one encoder thread per stream suffices
        options = {} if gop is None else {"g": str(gop)}
        if self.codec == "libx264":
            stream.options = {**options, "crf": str(crf), "preset": "veryfast", "bf": "0"}
        else:
            stream.options = options
            stream.codec_context.qscale = 2
        self._stream = stream

    def write(self, image: np.ndarray) -> None:
        """Append one H x W x 3 uint8 RGB frame."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"frame must be H x W x 3 uint8, got {image.shape} {image.dtype}")
        even = np.ascontiguousarray(image[: self._stream.height, : self._stream.width])
        frame = av.VideoFrame.from_ndarray(even, format="rgb24")
        frame.pts = self.frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def size_mb(self) -> float:
        """The file's size so far, MiB."""
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0

    def close(self) -> None:
        """Flush the encoder and finish the file."""
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
