"""Hypothesis strategies of model-server requests: a real request with up to three mutations, each mutation saying
whether the request is now malformed and which words the server's error must use.

A ``Case`` is the serialized request and its ``Fault``s. ``expect`` is the property every server must keep: a
request with a certain fault gets INVALID_ARGUMENT naming one of them, a request with none gets OK, a request with
only uncertain faults (a partial JPEG may decode) gets one or the other, and a request over the message limit gets
gRPC's RESOURCE_EXHAUSTED. Never UNKNOWN, INTERNAL or a dead server.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import grpc
import numpy as np
from google.protobuf.message import Message
from hypothesis import strategies as st

from robot_agent.twin.tableware import OBJECTS
from trisystem.v1 import common_pb2
from trisystem.views import CAMERAS

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
Draw = Callable[[st.SearchStrategy], object]

# Text a client might send: any unicode scalar, invisible and bidirectional controls, confusables of real names,
# and strings far longer than any real one.
ODD_TEXT = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["", " ", "\x00", "\u200b", "\u202eevil", "\U0001f916\U0001f9be", "e\u0301", "\ufeff",
                     "\uff43\uff41\uff4d", "cam_high ", "CAM_HIGH", "cam_h\u0456gh", "plate\x00", "\ud7ff\ue000"]),
    st.integers(1_000, 200_000).map(lambda n: "x" * n),
)
INTERESTING_INTS = [0, 1, -1, 2, 13, 15, 223, 225, 2**31 - 1, -(2**31), 2**32, 2**62, -(2**63), 2**63 - 1]
NON_FINITE = [math.nan, math.inf, -math.inf]


@dataclass(frozen=True)
class Contract:
    """What a server's ``Describe`` promises: the cameras it reads and their size (0: any size), the state size,
    whether it reads the twin's privileged truth (then it needs every object and sane poses)."""

    cameras: tuple[str, ...]
    image_size: int
    state_dim: int
    reads_privileged: bool
    horizon: int = 0  # the Cerebellum's default chunk length H

    @classmethod
    def of(cls, card: common_pb2.ModelCard) -> Contract:
        return cls(tuple(card.cameras), int(card.image_height), int(card.state_dim), bool(card.reads_privileged),
                   int(card.horizon))


@dataclass(frozen=True)
class Fault:
    """One thing made wrong; the error must mention one of ``names`` (case-insensitive)."""

    what: str
    names: tuple[str, ...]
    certain: bool = True  # False: serving the request is right too


class Case:
    """A serialized request and what is wrong with it (a plain class: hypothesis prints failing cases with this
    ``repr``, not the megabytes of the payload)."""

    def __init__(self, payload: bytes, faults: list[Fault]) -> None:
        self.payload = payload
        self.faults = faults

    def __repr__(self) -> str:
        return f"Case({len(self.payload)} bytes, faults={[f.what for f in self.faults]})"


def expect(case: Case, code: grpc.StatusCode, details: str) -> None:
    """The property: what a correct server answers to ``case``."""
    told = f"{[f.what for f in case.faults]} -> {code.name}: {details[:300]!r}"
    if len(case.payload) > MAX_MESSAGE_BYTES:
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in details, told
        return
    if any(f.certain for f in case.faults):
        assert code == grpc.StatusCode.INVALID_ARGUMENT, told
    elif case.faults:
        assert code in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT), told
    else:
        assert code == grpc.StatusCode.OK, told
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        assert any(n.lower() in details.lower() for f in case.faults for n in f.names), told


def call(channel: grpc.Channel, method: str, payload: bytes, timeout: float = 10.0) -> tuple[grpc.StatusCode, str]:
    """One unary call of ``method`` ("/pkg.Service/Method") with raw bytes; its status code and details."""
    rpc = channel.unary_unary(method, request_serializer=lambda b: b, response_deserializer=lambda b: b)
    try:
        rpc(payload, timeout=timeout)
    except grpc.RpcError as e:
        return e.code(), e.details() or ""
    return grpc.StatusCode.OK, ""


# ---- frames ------------------------------------------------------------------------------------------------------
def jpeg(frame: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return buf.tobytes()


def jpeg_claiming(height: int, width: int) -> bytes:
    """A small real JPEG whose header claims ``height`` x ``width`` (a decompression bomb's header)."""
    data = bytearray(jpeg(np.zeros((16, 16, 3), np.uint8)))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _raw(img: common_pb2.Image, frame: np.ndarray) -> None:
    img.raw.data = frame.tobytes()
    img.raw.height, img.raw.width, img.raw.channels = frame.shape


# ---- mutations -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mutation:
    """A change to a request, drawn at most once per case; ``order`` runs removals, then additions, then changes
    that overwrite a value without a certain fault, then edits, then rewrites, so that no later mutation undoes an
    earlier one's fault (by removing or overwriting what it broke). Every edit that replaces a frame is itself a
    certain fault."""

    name: str
    order: int
    apply: Callable[[Draw, Message, Contract], Fault | None]


def _state(request: Message) -> np.ndarray:
    return np.frombuffer(request.observation.state.data, dtype="<f4").copy()


def state_dtype(draw: Draw, request: Message, c: Contract) -> Fault:
    dtype = draw(st.one_of(st.sampled_from(["float64", "int32", "uint8", "int64", "float16", "complex64", "<f4",
                                            "f4", "object"]), ODD_TEXT).filter(lambda d: d != "float32"))
    request.observation.state.dtype = dtype
    return Fault(f"state dtype {dtype[:20]!r}", ("state",))


def state_shape(draw: Draw, request: Message, c: Contract) -> Fault:
    shape = draw(st.lists(st.one_of(st.sampled_from(INTERESTING_INTS), st.integers(-(2**63), 2**63 - 1)),
                          max_size=10).filter(lambda s: s != [c.state_dim]))
    request.observation.state.ClearField("shape")
    request.observation.state.shape.extend(shape)
    return Fault(f"state shape {shape}", ("state",))


def state_bytes(draw: Draw, request: Message, c: Contract) -> Fault:
    data = request.observation.state.data
    cut = draw(st.integers(-len(data), 64).filter(lambda n: n != 0))
    request.observation.state.data = data[:cut] if cut < 0 else data + bytes(cut)
    return Fault(f"state bytes {cut:+d}", ("state",))


def state_non_finite(draw: Draw, request: Message, c: Contract) -> Fault:
    s = _state(request)
    s[draw(st.integers(0, len(s) - 1))] = draw(st.sampled_from(NON_FINITE))
    request.observation.state.data = s.tobytes()
    return Fault("state NaN/inf", ("state",))


def state_extreme(draw: Draw, request: Message, c: Contract) -> Fault:
    s = _state(request)
    s[draw(st.integers(0, len(s) - 1))] = draw(st.sampled_from([1e30, -1e30, 3.4e38, 1e-45, 100.0]))
    request.observation.state.data = s.tobytes()
    return Fault("state far outside any joint range", ("state",), certain=False)


def state_missing(draw: Draw, request: Message, c: Contract) -> Fault:
    request.observation.ClearField("state")
    return Fault("no state", ("state",))


def _pick_image(draw: Draw, request: Message) -> common_pb2.Image | None:
    images = request.observation.images
    return images[draw(st.integers(0, len(images) - 1))] if len(images) else None


def drop_camera(draw: Draw, request: Message, c: Contract) -> Fault | None:
    images = request.observation.images
    if not len(images):
        return None
    camera = images[draw(st.integers(0, len(images) - 1))].camera
    kept = [img for img in images if img.camera != camera]
    del images[:]
    images.extend(kept)
    return Fault(f"no {camera}", (camera,)) if camera in c.cameras else None


def unknown_camera(draw: Draw, request: Message, c: Contract) -> Fault:
    name = draw(ODD_TEXT.filter(lambda n: n not in CAMERAS))
    img = request.observation.images.add(camera=name)
    _raw(img, np.zeros((c.image_size or 224, c.image_size or 224, 3), np.uint8))
    return Fault(f"camera {name[:20]!r}", ("unknown camera",))


def duplicate_camera(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    request.observation.images.append(img)
    return Fault(f"{img.camera} twice", ("appears twice",))


def raw_dims(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None or img.WhichOneof("payload") != "raw":
        return None
    dims = st.one_of(st.sampled_from(INTERESTING_INTS).filter(lambda d: -(2**31) <= d < 2**31),
                     st.integers(-(2**31), 2**31 - 1))
    h, w, ch = draw(st.tuples(dims, dims, dims).filter(lambda t: t != (img.raw.height, img.raw.width, 3)))
    img.raw.height, img.raw.width, img.raw.channels = h, w, ch
    return Fault(f"{img.camera} raw {h}x{w}x{ch}", (img.camera,))


def raw_bytes(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None or img.WhichOneof("payload") != "raw":
        return None
    cut = draw(st.integers(-1000, 1000).filter(lambda n: n != 0))
    img.raw.data = img.raw.data[:cut] if cut < 0 else img.raw.data + bytes(cut)
    return Fault(f"{img.camera} raw bytes {cut:+d}", (img.camera,))


def frame_size(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    h, w = draw(st.tuples(st.integers(1, 300), st.integers(1, 300)).filter(lambda t: t != (c.image_size,) * 2))
    frame = np.full((h, w, 3), 7, np.uint8)
    if draw(st.booleans()):
        _raw(img, frame)
    else:
        img.jpeg = jpeg(frame)
    return Fault(f"{img.camera} {h}x{w}", (img.camera,)) if c.image_size else None


def jpeg_garbage(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    img.jpeg = draw(st.sampled_from([b"", b"\xff\xd8"])) + draw(st.binary(max_size=2000))
    return Fault(f"{img.camera} garbage JPEG", (img.camera,))


def jpeg_truncated(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    data = jpeg(np.full((c.image_size or 224, c.image_size or 224, 3), 99, np.uint8))
    img.jpeg = data[:draw(st.integers(0, len(data) - 1))]
    return Fault(f"{img.camera} truncated JPEG", (img.camera,), certain=False)  # a partial scan still decodes


def jpeg_bomb(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    h, w = draw(st.sampled_from([(65_000, 65_000), (30_000, 30_000), (4097, 4097), (1, 65_000)]))
    img.jpeg = jpeg_claiming(h, w)
    return Fault(f"{img.camera} JPEG header {h}x{w}", (img.camera,))


def jpeg_valid(draw: Draw, request: Message, c: Contract) -> None:
    for img in request.observation.images:
        r = img.raw
        if img.WhichOneof("payload") == "raw" and r.channels == 3 and len(r.data) == r.height * r.width * 3 > 0:
            img.jpeg = jpeg(np.frombuffer(r.data, np.uint8).reshape(r.height, r.width, 3))
    return None


def no_payload(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    img.ClearField(img.WhichOneof("payload") or "raw")
    return Fault(f"{img.camera} without payload", (img.camera,))


def huge_frame(draw: Draw, request: Message, c: Contract) -> Fault | None:
    img = _pick_image(draw, request)
    if img is None:
        return None
    _raw(img, np.zeros((2000, 2000, 3), np.uint8))  # 12 MB, under the message limit
    return Fault(f"{img.camera} 2000x2000", (img.camera,)) if c.image_size else None


def oversized(draw: Draw, request: Message, c: Contract) -> Fault:
    request.observation.robot_id = "x" * (MAX_MESSAGE_BYTES + 1024)
    return Fault("over the message limit", ("larger than max",))


def _objects(request: Message) -> Sequence[common_pb2.ObjectPose]:
    obs = request.observation
    return obs.privileged.objects if obs.HasField("privileged") else []


def privileged_missing(draw: Draw, request: Message, c: Contract) -> Fault | None:
    request.observation.ClearField("privileged")
    return Fault("no privileged truth", ("privileged",)) if c.reads_privileged else None


def privileged_drop_object(draw: Draw, request: Message, c: Contract) -> Fault | None:
    objects = _objects(request)
    if not objects:
        return None
    del objects[draw(st.integers(0, len(objects) - 1))]  # type: ignore[attr-defined]
    return Fault("an object missing", ("privileged",)) if c.reads_privileged else None


def privileged_lengths(draw: Draw, request: Message, c: Contract) -> Fault | None:
    objects = _objects(request)
    if not objects:
        return None
    o = objects[draw(st.integers(0, len(objects) - 1))]
    position, quaternion = draw(st.tuples(st.integers(0, 6), st.integers(0, 6)).filter(lambda t: t != (3, 4)))
    o.ClearField("position")
    o.ClearField("quaternion")
    o.position.extend([0.1] * position)
    o.quaternion.extend([1.0] + [0.0] * (quaternion - 1) if quaternion else [])
    return Fault(f"{o.name} pose of {position}+{quaternion} numbers", ("privileged",))


def privileged_non_finite(draw: Draw, request: Message, c: Contract) -> Fault | None:
    objects = _objects(request)
    if not objects:
        return None
    o = objects[draw(st.integers(0, len(objects) - 1))]
    values = o.position if draw(st.booleans()) else o.quaternion
    values[draw(st.integers(0, len(values) - 1))] = draw(st.sampled_from(NON_FINITE))
    return Fault(f"{o.name} pose NaN/inf", ("privileged",))


def privileged_far(draw: Draw, request: Message, c: Contract) -> Fault | None:
    objects = _objects(request)
    if not objects:
        return None
    o = objects[draw(st.integers(0, len(objects) - 1))]
    o.position[draw(st.integers(0, 2))] = draw(st.sampled_from([1e6, -1e300, 1e308, 11.0]))
    return Fault(f"{o.name} far away", ("privileged",)) if c.reads_privileged else None


def privileged_quaternion(draw: Draw, request: Message, c: Contract) -> Fault | None:
    objects = _objects(request)
    if not objects:
        return None
    o = objects[draw(st.integers(0, len(objects) - 1))]
    q = draw(st.sampled_from([[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], [1e300, 1e300, 0.0, 0.0], [0.5] * 3 + [0.0]]))
    o.ClearField("quaternion")
    o.quaternion.extend(q)
    return Fault(f"{o.name} quaternion {q}", ("privileged",)) if c.reads_privileged else None


def privileged_text(draw: Draw, request: Message, c: Contract) -> None:
    truth = request.observation.privileged
    if not request.observation.HasField("privileged"):
        return None
    truth.scenario = draw(ODD_TEXT)
    truth.subtask_in_progress = draw(ODD_TEXT)
    truth.completed_subtasks.append(draw(ODD_TEXT))
    truth.fallen_objects.append(draw(ODD_TEXT))
    truth.sim_time = draw(st.floats(allow_nan=False, allow_infinity=False))
    return None


def privileged_extra_object(draw: Draw, request: Message, c: Contract) -> None:
    if request.observation.HasField("privileged"):
        request.observation.privileged.objects.add(name=draw(ODD_TEXT.filter(lambda n: n not in OBJECTS)),
                                                   position=[0.0, 0.0, 0.8], quaternion=[1.0, 0.0, 0.0, 0.0])
    return None


def privileged_sim_time(draw: Draw, request: Message, c: Contract) -> Fault | None:
    if not request.observation.HasField("privileged"):
        return None
    request.observation.privileged.sim_time = draw(st.sampled_from(NON_FINITE))
    return Fault("sim_time NaN/inf", ("privileged",))


def odd_identity(draw: Draw, request: Message, c: Contract) -> None:
    obs = request.observation
    obs.robot_id = draw(ODD_TEXT)
    obs.seq = draw(st.integers(0, 2**64 - 1))
    obs.capture_time = draw(st.floats())
    obs.actions_buffered = draw(st.integers(0, 2**32 - 1))
    obs.epoch_executing = draw(st.integers(0, 2**64 - 1))
    return None


OBSERVATION_MUTATIONS = [
    *(Mutation(f.__name__, 0, f) for f in (privileged_missing, privileged_drop_object, drop_camera)),
    *(Mutation(f.__name__, 1, f) for f in (unknown_camera, duplicate_camera, privileged_extra_object)),
    # uncertain or benign changes that overwrite a value: before the edits whose faults they would erase
    *(Mutation(f.__name__, 2, f) for f in (jpeg_valid, state_extreme, jpeg_truncated, privileged_far,
                                           privileged_quaternion, privileged_text)),
    *(Mutation(f.__name__, 3, f) for f in (
        state_dtype, state_shape, state_non_finite, raw_dims, raw_bytes, frame_size, jpeg_garbage, jpeg_bomb,
        no_payload, huge_frame, privileged_non_finite, privileged_sim_time)),
    # these rewrite what the edits above read (a state's bytes, an object's pose): they come last
    *(Mutation(f.__name__, 4, f) for f in (state_bytes, state_missing, privileged_lengths)),
]
# What only a model server must shrug off: an observation's identity and counters are the orchestrator's business.
SERVER_MUTATIONS = [Mutation("odd_identity", 3, odd_identity), Mutation("oversized", 4, oversized)]


def text_field(field: str, allowed: Sequence[str], order: int = 3) -> Mutation:
    """Set ``field`` to one of ``allowed`` (fine) or to odd text (a fault naming the field)."""
    def apply(draw: Draw, request: Message, c: Contract) -> Fault | None:
        value = draw(st.one_of(st.sampled_from(list(allowed)), ODD_TEXT))
        setattr(request, field, value)
        return None if value in allowed else Fault(f"{field} {value[:30]!r}", (field,))
    return Mutation(field, order, apply)


def no_observation() -> Mutation:
    def apply(draw: Draw, request: Message, c: Contract) -> Fault:
        request.ClearField("observation")
        return Fault("no observation", ("observation",))
    return Mutation("no_observation", 5, apply)


def requests(base: Message, contract: Contract, mutations: Sequence[Mutation]) -> st.SearchStrategy[Case]:
    """``base`` with up to three of ``mutations`` applied (``no_observation`` replaces what the others broke)."""
    @st.composite
    def build(draw: Draw) -> Case:
        request = type(base)()
        request.CopyFrom(base)
        faults: list[Fault] = []
        chosen = draw(st.lists(st.sampled_from(list(mutations)), max_size=3, unique_by=lambda m: m.name))
        for m in sorted(chosen, key=lambda m: m.order):
            fault = m.apply(draw, request, contract)
            if m.name == "no_observation":
                faults = []
            if fault is not None:
                faults.append(fault)
        return Case(request.SerializeToString(), faults)
    return build()


def raw_payloads(valid: bytes) -> st.SearchStrategy[Case]:
    """Bytes that are mostly not a request: random, or a valid request truncated, with a flipped byte, or with
    junk appended (no faults listed: a correct server answers OK or INVALID_ARGUMENT)."""
    n = len(valid)
    return st.one_of(
        st.binary(max_size=4096),
        st.integers(0, max(0, n - 1)).map(lambda i: valid[:i]),
        st.tuples(st.integers(0, max(0, n - 1)), st.integers(1, 255)).map(
            lambda t: valid[:t[0]] + bytes([valid[t[0]] ^ t[1]]) + valid[t[0] + 1:] if n else b""),
        st.binary(min_size=1, max_size=64).map(lambda junk: valid + junk),
    ).map(lambda payload: Case(payload, []))
