"""Everything between a received action chunk and the motors, in one place that a property test can drive.

``admit`` decodes a chunk and validates it (a tensor that does not decode, a wrong shape, NaN or inf: refused,
the buffer cleared so the robot holds) and offers it to the epoch-aware buffer (a stale epoch, an out-of-order
answer, or one with nothing left to run: refused). ``next_command`` pops the next action and clamps it into the
joint limits and the maximum joint speed. Every refusal and every limited action is counted on ``AgentMetrics``.
"""

from __future__ import annotations

import numpy as np

from robot_agent.buffer import ActionBuffer, Admission, BufferedAction
from robot_agent.metrics import AgentMetrics
from robot_agent.robot import RobotSpec
from robot_agent.safety import ActionRejected, Clamped, SafetyFilter
from trisystem import codec
from trisystem.v1 import common_pb2


class ActionGuard:
    """The safety filter and the action buffer of one robot, with their counters."""

    def __init__(self, spec: RobotSpec, dt: float, metrics: AgentMetrics) -> None:
        self.safety = SafetyFilter(spec, dt=dt)
        self.buffer = ActionBuffer()
        self.metrics = metrics

    def admit(self, chunk: common_pb2.ActionChunk, skip: int) -> Admission:
        """Buffer a chunk, or say why not. ``ActionRejected`` (counted, buffer cleared) for one that must never
        run: the plan that produced garbage is not trusted further."""
        try:
            try:
                decoded = codec.tensor_from_proto(chunk.actions, name="action chunk", dtype="float32", finite=False)
            except codec.CodecError as e:
                raise ActionRejected(str(e), "malformed") from None
            actions = self.safety.validate_chunk(decoded)
        except ActionRejected as e:
            self.buffer.clear()
            self.metrics.rejected[e.reason].inc()
            raise
        admission = self.buffer.put_chunk(actions, epoch=chunk.epoch, observation_seq=chunk.observation_seq,
                                          skip=skip)
        if not admission.accepted:
            self.metrics.rejected[admission.kind].inc()
        return admission

    def next_command(self, previous: np.ndarray) -> tuple[BufferedAction, Clamped] | None:
        """The next buffered action and its command clamped against ``previous`` (the command last applied), or
        None: hold. ``ActionRejected`` (counted, buffer cleared) if the action no longer validates."""
        item = self.buffer.pop()
        if item is None:
            self.metrics.held.inc()
            return None
        try:
            clamped = self.safety.clamp(item.action, previous)
        except ActionRejected as e:
            self.buffer.clear()
            self.metrics.rejected[e.reason].inc()
            self.metrics.held.inc()
            raise
        if clamped.joint_limited:
            self.metrics.limited["joint"].inc()
        if clamped.speed_limited:
            self.metrics.limited["speed"].inc()
        self.metrics.executed.inc()
        return item, clamped
