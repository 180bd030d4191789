"""Conversions between numpy / the ground floor's dataclasses (observation, verdict) and the ``trisystem.v1``
messages, with validation.

Every decode checks what it is given and raises ``CodecError`` (a ``ValueError``) whose message names the
problem, so servers can answer INVALID_ARGUMENT with it. No pickle anywhere.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping

import cv2
import numpy as np
from PIL import Image as PILImage

from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation
from trisystem.v1 import common_pb2 as pb
from trisystem.v1 import critic_pb2 as critic_pb
from trisystem.verdict import Verdict

ALLOWED_DTYPES = ("float32", "float64", "uint8", "int32", "int64")
MAX_TENSOR_DIMS = 8
# A frame larger than this is refused before it is decoded: a few bytes of JPEG header can claim gigapixels.
MAX_FRAME_PIXELS = 4096 * 4096


class CodecError(ValueError):
    """A message that cannot be decoded; the text says what was wrong."""


def tensor_to_proto(array: np.ndarray) -> pb.Tensor:
    """Encode an array as row-major little-endian bytes + shape + dtype."""
    a = np.ascontiguousarray(array)
    if a.dtype.name not in ALLOWED_DTYPES:
        raise CodecError(f"dtype {a.dtype.name} not allowed; use one of {ALLOWED_DTYPES}")
    return pb.Tensor(data=a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes(), shape=list(a.shape),
                     dtype=a.dtype.name)


def tensor_from_proto(t: pb.Tensor, *, name: str = "tensor", shape: tuple[int | None, ...] | None = None,
                      dtype: str | None = None, finite: bool = True) -> np.ndarray:
    """Decode a tensor, checking dtype, byte count, expected shape (None = any size) and finiteness."""
    if t.dtype not in ALLOWED_DTYPES:
        raise CodecError(f"{name}: dtype {t.dtype!r} not allowed; use one of {ALLOWED_DTYPES}")
    if dtype is not None and t.dtype != dtype:
        raise CodecError(f"{name}: dtype {t.dtype} given, {dtype} expected")
    dims = tuple(int(d) for d in t.shape)
    if len(dims) > MAX_TENSOR_DIMS:
        raise CodecError(f"{name}: {len(dims)} dimensions, at most {MAX_TENSOR_DIMS}")
    if any(d < 0 for d in dims):
        raise CodecError(f"{name}: negative dimension in shape {dims}")
    if shape is not None and (len(dims) != len(shape)
                              or any(e is not None and e != d for e, d in zip(shape, dims, strict=True))):
        raise CodecError(f"{name}: shape {dims} given, {shape} expected")
    dt = np.dtype(t.dtype).newbyteorder("<")
    expected = math.prod(dims) * dt.itemsize  # Python ints: a huge shape cannot wrap around to a small count
    if len(t.data) != expected:
        raise CodecError(f"{name}: {len(t.data)} bytes for shape {dims} of {t.dtype} ({expected} expected)")
    a = np.frombuffer(t.data, dtype=dt).reshape(dims).astype(t.dtype, copy=False)
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        raise CodecError(f"{name}: contains NaN or inf")
    return a


def _check_frame(camera: str, frame: np.ndarray) -> None:
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise CodecError(f"camera {camera}: frame must be H x W x 3 uint8, got {frame.shape} {frame.dtype}")


def image_to_proto(camera: str, frame: np.ndarray, *, jpeg_quality: int | None = None) -> pb.Image:
    """Encode an H x W x 3 uint8 RGB frame raw (default) or as JPEG."""
    if jpeg_quality is None:
        img = pb.Image()
        _raw_into(img, camera, frame)
        return img
    _check_frame(camera, frame)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise CodecError(f"camera {camera}: JPEG encoding failed")
    return pb.Image(camera=camera, jpeg=buf.tobytes())


def frame_size(img: pb.Image) -> tuple[int, int]:
    """(height, width) of a frame from its raw dimensions or its JPEG header, without decoding any pixel;
    ``CodecError`` for a frame that is malformed, not JPEG, or larger than ``MAX_FRAME_PIXELS``."""
    kind = img.WhichOneof("payload")
    if kind == "raw":
        r = img.raw
        if r.channels != 3 or r.height <= 0 or r.width <= 0:
            raise CodecError(f"camera {img.camera}: raw frame {r.height}x{r.width}x{r.channels}, need HxWx3")
        expected = r.height * r.width * r.channels
        if len(r.data) != expected:
            raise CodecError(f"camera {img.camera}: raw frame has {len(r.data)} bytes, {expected} expected "
                             f"for {r.height}x{r.width}x3 (truncated?)")
        return r.height, r.width
    if kind == "jpeg":
        try:
            with PILImage.open(io.BytesIO(img.jpeg), formats=["JPEG"]) as header:  # parses the header only
                width, height = header.size
        except PILImage.UnidentifiedImageError:
            raise CodecError(f"camera {img.camera}: JPEG data does not decode (truncated or corrupt): no JPEG "
                             "header") from None
        except (OSError, ValueError, PILImage.DecompressionBombError) as e:
            raise CodecError(f"camera {img.camera}: JPEG data does not decode (truncated or corrupt): {e}") from None
        if width * height > MAX_FRAME_PIXELS:
            raise CodecError(f"camera {img.camera}: JPEG frame {height}x{width} exceeds {MAX_FRAME_PIXELS} pixels")
        return height, width
    raise CodecError(f"camera {img.camera}: image has no payload")


def image_from_proto(img: pb.Image, size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode a frame to H x W x 3 uint8 RGB; truncated or corrupt data, or a (height, width) other than ``size``,
    raises ``CodecError`` (the size is checked before any pixel is decoded)."""
    height, width = frame_size(img)
    if size is not None and (height, width) != size:
        raise CodecError(f"camera {img.camera}: frame {height}x{width}, {size[0]}x{size[1]} expected")
    if img.WhichOneof("payload") == "raw":
        return np.frombuffer(img.raw.data, dtype=np.uint8).reshape(height, width, 3)
    decoded = cv2.imdecode(np.frombuffer(img.jpeg, dtype=np.uint8),
                           cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)  # frames as captured
    if decoded is None or decoded.shape[:2] != (height, width):
        raise CodecError(f"camera {img.camera}: JPEG data does not decode (truncated or corrupt)")
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def truth_to_proto(truth: PrivilegedTruth) -> pb.PrivilegedTruth:
    """Encode the twin's privileged truth."""
    return pb.PrivilegedTruth(
        scenario=truth.scenario,
        objects=[pb.ObjectPose(name=o.name, position=list(o.position), quaternion=list(o.quaternion))
                 for o in truth.objects],
        subtask_in_progress=truth.subtask_in_progress,
        completed_subtasks=list(truth.completed_subtasks),
        fallen_objects=list(truth.fallen_objects),
        task_success=truth.task_success,
        sim_time=truth.sim_time,
        push_time=truth.push_time,
    )


def truth_from_proto(t: pb.PrivilegedTruth) -> PrivilegedTruth:
    """Decode the twin's privileged truth, checking each pose."""
    objects = []
    for o in t.objects:
        if len(o.position) != 3 or len(o.quaternion) != 4:
            raise CodecError(f"privileged object {o.name!r}: position needs 3 and quaternion 4 numbers")
        if not (np.isfinite(o.position).all() and np.isfinite(o.quaternion).all()):
            raise CodecError(f"privileged object {o.name!r}: pose contains NaN or inf")
        objects.append(ObjectPose(o.name, tuple(o.position), tuple(o.quaternion)))  # type: ignore[arg-type]
    if not math.isfinite(t.sim_time):
        raise CodecError(f"privileged sim_time {t.sim_time} is not finite")
    return PrivilegedTruth(
        scenario=t.scenario,
        objects=tuple(objects),
        subtask_in_progress=t.subtask_in_progress,
        completed_subtasks=tuple(t.completed_subtasks),
        fallen_objects=tuple(t.fallen_objects),
        task_success=t.task_success,
        sim_time=t.sim_time,
        push_time=t.push_time if t.HasField("push_time") else None,
    )


def observation_to_proto(obs: RobotObservation, *, robot_id: str, seq: int, capture_time: float,
                         actions_buffered: int = 0, epoch_executing: int = 0, tick: int = 0,
                         jpeg_quality: int | None = None, out: pb.Observation | None = None) -> pb.Observation:
    """Encode a robot observation for the wire.

    ``out`` (e.g. ``request.observation`` of an enclosing message) is filled in place and returned: building the
    frames inside their final message avoids copying ≈450 kB per nested-message assignment (≈0.6 ms each here).
    """
    msg = pb.Observation() if out is None else out
    msg.Clear()
    msg.robot_id, msg.seq, msg.capture_time = robot_id, seq, capture_time
    msg.actions_buffered, msg.epoch_executing, msg.tick = actions_buffered, epoch_executing, tick
    for cam, frame in obs.images.items():
        if jpeg_quality is None:
            _raw_into(msg.images.add(), cam, frame)
        else:
            msg.images.append(image_to_proto(cam, frame, jpeg_quality=jpeg_quality))
    msg.state.CopyFrom(tensor_to_proto(np.asarray(obs.state, dtype=np.float32)))
    if obs.privileged is not None:
        msg.privileged.CopyFrom(truth_to_proto(obs.privileged))
    return msg


def _raw_into(img: pb.Image, camera: str, frame: np.ndarray) -> None:
    """Fill ``img`` with a raw frame in place."""
    _check_frame(camera, frame)
    img.camera = camera
    h, w, c = frame.shape
    img.raw.data = np.ascontiguousarray(frame).tobytes()
    img.raw.height, img.raw.width, img.raw.channels = h, w, c


def check_observation(msg: pb.Observation, *, cameras: Iterable[str] | None = None, state_dim: int = 14,
                      image_size: int | None = None) -> None:
    """Validate an observation without decoding its frames (JPEG headers only): known cameras, each at most once,
    well-formed frames (of ``image_size`` if given), a finite state of ``state_dim``, a well-formed privileged
    block. ``CodecError`` names the first problem."""
    _checked_sizes(msg, cameras, image_size)
    _checked_state(msg, state_dim)
    if msg.HasField("privileged"):
        truth_from_proto(msg.privileged)


def _checked_sizes(msg: pb.Observation, cameras: Iterable[str] | None,
                   image_size: int | None) -> dict[str, tuple[int, int]]:
    known = tuple(cameras) if cameras is not None else None
    sizes: dict[str, tuple[int, int]] = {}
    for img in msg.images:
        if known is not None and img.camera not in known:
            raise CodecError(f"unknown camera {img.camera!r}; expected one of {list(known)}")
        if img.camera in sizes:
            raise CodecError(f"camera {img.camera!r} appears twice")
        size = frame_size(img)
        if image_size is not None and size != (image_size, image_size):
            raise CodecError(f"camera {img.camera}: frame {size[0]}x{size[1]}, {image_size}x{image_size} expected")
        sizes[img.camera] = size
    return sizes


def _checked_state(msg: pb.Observation, state_dim: int) -> np.ndarray:
    if not msg.HasField("state"):
        raise CodecError("observation has no state")
    return tensor_from_proto(msg.state, name="state", shape=(state_dim,), dtype="float32")


def observation_from_proto(msg: pb.Observation, *, cameras: Iterable[str] | None = None,
                           state_dim: int = 14, image_size: int | None = None) -> RobotObservation:
    """Decode and validate an observation: known cameras only, frame size, state shape and finiteness."""
    sizes = _checked_sizes(msg, cameras, image_size)  # every frame's size before any pixel is decoded
    state = _checked_state(msg, state_dim)
    images = {img.camera: image_from_proto(img, sizes[img.camera]) for img in msg.images}
    privileged = truth_from_proto(msg.privileged) if msg.HasField("privileged") else None
    return RobotObservation(images=images, state=state, privileged=privileged)


def chunk_to_proto(actions: np.ndarray, *, epoch: int, observation_seq: int, dt: float, model_seconds: float,
                   subtask: str) -> pb.ActionChunk:
    """Encode an (H, action_dim) float32 action chunk."""
    a = np.asarray(actions, dtype=np.float32)
    if a.ndim != 2:
        raise CodecError(f"action chunk must be (H, action_dim), got shape {a.shape}")
    return pb.ActionChunk(actions=tensor_to_proto(a), epoch=epoch, observation_seq=observation_seq, dt=dt,
                          model_seconds=model_seconds, subtask=subtask)


def chunk_from_proto(msg: pb.ActionChunk, *, action_dim: int = 14) -> np.ndarray:
    """Decode an action chunk, checking its shape, dtype and finiteness."""
    return tensor_from_proto(msg.actions, name="action chunk", shape=(None, action_dim), dtype="float32")


def frames_by_camera(images: Mapping[str, np.ndarray], cameras: Iterable[str]) -> list[np.ndarray]:
    """The frames in the order of ``cameras``; ``CodecError`` naming any missing camera."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise CodecError(f"observation lacks cameras {missing}")
    return [images[c] for c in cameras]


_VERDICT_KINDS = {"progress": critic_pb.Verdict.PROGRESS, "anomaly": critic_pb.Verdict.ANOMALY,
                  "no_verdict": critic_pb.Verdict.NO_VERDICT}
_VERDICT_NAMES = {wire: name for name, wire in _VERDICT_KINDS.items()}


def verdict_to_proto(v: Verdict, bins: int) -> critic_pb.Verdict:
    """The wire form of a verdict; ``RuntimeError`` (INTERNAL) for an inconsistent one, a backend bug."""
    if v.kind not in _VERDICT_KINDS:
        raise RuntimeError(f"backend returned verdict kind {v.kind!r}")
    msg = critic_pb.Verdict(kind=_VERDICT_KINDS[v.kind], text=v.text)
    if v.kind == "progress":
        if v.value is None or v.bin is None or not 0 <= v.bin < bins or not -1.0 <= v.value <= 0.0:
            raise RuntimeError(f"backend returned an inconsistent progress verdict {v}")
        msg.value, msg.bin = v.value, v.bin
    return msg


def verdict_from_proto(msg: critic_pb.Verdict) -> Verdict:
    """A wire verdict as a ``Verdict``; ``CodecError`` for an unset kind or a progress value outside [-1, 0]."""
    kind = _VERDICT_NAMES.get(msg.kind)
    if kind is None:
        raise CodecError(f"verdict kind {msg.kind} is not progress, anomaly or no_verdict")
    if kind == "progress":
        if not (math.isfinite(msg.value) and -1.0 <= msg.value <= 0.0):
            raise CodecError(f"progress value {msg.value} outside [-1, 0]")
        return Verdict(kind="progress", text=msg.text, value=msg.value, bin=msg.bin)
    return Verdict(kind=kind, text=msg.text)
