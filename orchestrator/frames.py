"""The frame path: the image bytes an observation carries, and an observation cut down to the cameras a model
server reads (its ``Describe`` card), so a server that reads no frame (the twin's oracle and scripted backends) is
sent none and one that reads two views is sent two."""

from __future__ import annotations

from trisystem.v1 import common_pb2


def frame_bytes(observation: common_pb2.Observation) -> int:
    """The bytes of the observation's frames (their pixel data, raw or JPEG)."""
    return sum(len(image.raw.data) if image.HasField("raw") else len(image.jpeg) for image in observation.images)


def only_cameras(observation: common_pb2.Observation, cameras: frozenset[str] | None) -> common_pb2.Observation:
    """``observation`` with the frames of ``cameras`` only; unchanged when ``cameras`` is None (not known) or holds
    every camera it carries."""
    if cameras is None or all(image.camera in cameras for image in observation.images):
        return observation
    kept = common_pb2.Observation(robot_id=observation.robot_id, seq=observation.seq,
                                  capture_time=observation.capture_time,
                                  images=[image for image in observation.images if image.camera in cameras],
                                  actions_buffered=observation.actions_buffered,
                                  epoch_executing=observation.epoch_executing, tick=observation.tick)
    if observation.HasField("state"):
        kept.state.CopyFrom(observation.state)
    if observation.HasField("privileged"):
        kept.privileged.CopyFrom(observation.privileged)
    return kept
