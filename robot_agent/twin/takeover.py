"""A learned policy drives the start of a subtask's attempt, then the scripted expert takes over from the state the
policy left: recordings of recoveries from the states a learned Cerebellum actually reaches (DAgger's idea, with
the expert acting from those states instead of relabelling them).

The policy is any Cerebellum server, asked over gRPC with the runtime's ``Act`` contract, so the recorder needs no
model code and a remote pi0 serves as well as the local flow policy. Its frames are labelled with the fault kind
``policy`` (``trisystem.dataset.columns.POLICY_FAULT``): a trainer leaves them out, as it leaves out injected
faults, and learns from the expert's recovery.
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc
import numpy as np

from robot_agent.twin.faults import check_frames, check_rate
from trisystem.codec import chunk_from_proto, observation_to_proto
from trisystem.observation import RobotObservation
from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc


@dataclass(frozen=True)
class TakeoverConfig:
    """``rate``: probability that a subtask's first attempt starts under the policy; for ``frames`` (drawn in the
    range) frames, ``executed`` actions of each chunk before the next request (the runtime's pace at low water 10
    of 20)."""

    address: str
    rate: float = 0.5
    frames: tuple[int, int] = (40, 200)
    executed: int = 10
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        check_rate("takeover rate", self.rate)
        check_frames("takeover frames", self.frames)
        if self.executed < 1:
            raise ValueError(f"executed must be >= 1, got {self.executed}")


class PolicyDriver:
    """Chunks from a Cerebellum server for the frames the policy drives."""

    def __init__(self, config: TakeoverConfig) -> None:
        self.config = config
        self._channel = grpc.insecure_channel(config.address)
        self._stub = cerebellum_pb2_grpc.CerebellumStub(self._channel)
        self._seq = 0

    def chunk(self, images: dict[str, np.ndarray], state: np.ndarray, subtask: str, seed: int) -> np.ndarray:
        """The policy's chunk (H, 14) for this frame; ``seed`` (nonzero) seeds a sampling policy's noise."""
        self._seq += 1
        request = cerebellum_pb2.ActRequest(subtask=subtask, sample_seed=seed)
        observation_to_proto(RobotObservation(images=images, state=state), robot_id="recorder", seq=self._seq,
                             capture_time=0.0, out=request.observation)
        try:
            reply = self._stub.Act(request, timeout=self.config.timeout_s)
        except grpc.RpcError as e:
            raise RuntimeError(f"the takeover Cerebellum at {self.config.address} did not answer Act: "
                               f"{e.code().name}: {e.details()}") from None
        return chunk_from_proto(reply)

    def close(self) -> None:
        self._channel.close()
