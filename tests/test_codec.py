"""Wire codec: round trips, and every malformed input named in the error."""

import math

import numpy as np
import pytest

from trisystem import codec
from trisystem.codec import verdict_from_proto, verdict_to_proto
from trisystem.observation import ObjectPose, PrivilegedTruth, RobotObservation
from trisystem.v1 import critic_pb2
from trisystem.verdict import Verdict

CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def _obs(privileged=True):
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMS}
    truth = PrivilegedTruth("fallen", (ObjectPose("cup_a", (0.1, 0.2, 0.8), (1.0, 0.0, 0.0, 0.0)),),
                            fallen_objects=("cup_a",)) if privileged else None
    return RobotObservation(images=images, state=rng.standard_normal(14).astype(np.float32), privileged=truth)


def test_observation_round_trip_raw():
    obs = _obs()
    msg = codec.observation_to_proto(obs, robot_id="r0", seq=7, capture_time=1.5, actions_buffered=3)
    back = codec.observation_from_proto(msg, cameras=CAMS, image_size=224)
    for c in CAMS:
        np.testing.assert_array_equal(back.images[c], obs.images[c])
    np.testing.assert_array_equal(back.state, obs.state)
    assert back.privileged == obs.privileged
    assert msg.seq == 7 and msg.actions_buffered == 3


def test_jpeg_round_trip_is_close():
    frame = np.tile(np.linspace(0, 255, 224, dtype=np.uint8)[None, :, None], (224, 1, 3))
    back = codec.image_from_proto(codec.image_to_proto("cam_high", frame, jpeg_quality=90))
    assert back.shape == frame.shape and np.abs(back.astype(int) - frame).mean() < 3


def test_chunk_round_trip():
    a = np.arange(50 * 14, dtype=np.float32).reshape(50, 14)
    msg = codec.chunk_to_proto(a, epoch=3, observation_seq=9, dt=0.05, model_seconds=0.01, subtask="x")
    np.testing.assert_array_equal(codec.chunk_from_proto(msg), a)


@pytest.mark.parametrize("mutate, message", [
    (lambda m: setattr(m.images[0].raw, "data", m.images[0].raw.data[:-5]), "truncated"),
    (lambda m: setattr(m.images[0], "camera", "cam_belly"), "unknown camera 'cam_belly'"),
    (lambda m: m.state.CopyFrom(codec.tensor_to_proto(np.full(14, np.nan, np.float32))), "NaN"),
    (lambda m: m.state.CopyFrom(codec.tensor_to_proto(np.zeros(13, np.float32))), r"shape \(13,\)"),
    (lambda m: m.state.CopyFrom(codec.tensor_to_proto(np.zeros(14, np.float64))), "dtype float64"),
    (lambda m: m.images[0].ClearField("raw"), "no payload"),
    (lambda m: m.images[0].__setattr__("jpeg", b"\xff\xd8garbage"), "does not decode"),
])
def test_malformed_observation_is_named(mutate, message):
    msg = codec.observation_to_proto(_obs(), robot_id="r0", seq=1, capture_time=0.0)
    mutate(msg)
    with pytest.raises(codec.CodecError, match=message):
        codec.observation_from_proto(msg, cameras=CAMS, image_size=224)


def test_tensor_byte_count_checked():
    t = codec.tensor_to_proto(np.zeros((2, 3), np.float32))
    t.data = t.data[:-1]
    with pytest.raises(codec.CodecError, match="bytes for shape"):
        codec.tensor_from_proto(t)


def test_verdict_round_trip_and_errors() -> None:
    v = verdict_from_proto(critic_pb2.Verdict(kind=critic_pb2.Verdict.PROGRESS, value=-0.25, bin=75, text="75"))
    assert (v.kind, v.value, v.bin, v.text) == ("progress", -0.25, 75, "75")
    assert verdict_from_proto(critic_pb2.Verdict(kind=critic_pb2.Verdict.ANOMALY, text="<aci>")).kind == "anomaly"
    assert verdict_from_proto(critic_pb2.Verdict(kind=critic_pb2.Verdict.NO_VERDICT, text="x")).value is None
    with pytest.raises(ValueError, match="kind"):
        verdict_from_proto(critic_pb2.Verdict())
    with pytest.raises(ValueError, match="outside"):
        verdict_from_proto(critic_pb2.Verdict(kind=critic_pb2.Verdict.PROGRESS, value=0.5))
    with pytest.raises(ValueError, match="outside"):
        verdict_from_proto(critic_pb2.Verdict(kind=critic_pb2.Verdict.PROGRESS, value=math.nan))
    v = Verdict(kind="progress", text="75", value=-0.25, bin=75)
    assert verdict_from_proto(verdict_to_proto(v, bins=101)) == v
    with pytest.raises(RuntimeError, match="inconsistent"):
        verdict_to_proto(Verdict(kind="progress", text="75", value=-0.25, bin=101), bins=101)
