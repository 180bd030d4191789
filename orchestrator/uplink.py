"""What the orchestrator accepts from an agent on ``AgentLink.Connect`` (docs/architecture.md, "Data flow").

A hello first, then observations and reports. Each message is checked on arrival: a malformed one (a frame that
does not match its header, a NaN state, an observation older than the previous one, an unknown report kind, an
epoch near the end of uint64) raises ``UplinkError`` naming the message and the problem, and the stream ends
with INVALID_ARGUMENT carrying that text. Frames are checked from their raw sizes and JPEG headers only, never
decoded here: the model servers decode what they read.
"""

from __future__ import annotations

import math
import re

from trisystem import codec
from trisystem.v1 import agent_pb2, common_pb2
from trisystem.wire import Unparsable

# Epochs count preemptions and episodes. One near the end of uint64 is corrupt, and continuing above it (the
# orchestrator never lowers a robot's epoch) would overflow the next Flush.
MAX_EPOCH = 2**62
MAX_DIM = 1024  # state and action sizes
MAX_CAMERAS = 16
MAX_CONTROL_HZ = 1000.0
MAX_DETAIL_CHARS = 4096  # report details go into traces and events
MAX_PERIODS = 10_000  # per CONTROL_STATS; the agent sends one period per tick, about once a second
NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # robot ids and camera names


class UplinkError(ValueError):
    """A message the orchestrator refuses; ``reason`` is the metric label, the text says what was wrong."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def hello_of(first: agent_pb2.AgentUp | Unparsable) -> agent_pb2.AgentHello:
    """The hello that must open a stream; ``UplinkError`` for a first message that is none, or a bad hello."""
    if isinstance(first, Unparsable):
        raise UplinkError("unparsable", f"message 1 is {first.reason}")
    if first.WhichOneof("msg") != "hello":
        raise UplinkError("no_hello", "the first message on AgentLink must be a hello")
    check_hello(first.hello)
    return first.hello


def check_hello(hello: agent_pb2.AgentHello) -> None:
    """``UplinkError`` for a hello the orchestrator cannot drive a robot from."""
    if not hello.robot_id:
        raise UplinkError("bad_hello", "bad hello: robot_id is empty")
    if not NAME.fullmatch(hello.robot_id):
        raise UplinkError("bad_hello", f"bad hello: robot_id {hello.robot_id!r} must be 1-64 letters, digits, '_', "
                                   "'.' or '-'")
    if not (0 <= hello.state_dim <= MAX_DIM and 0 <= hello.action_dim <= MAX_DIM):
        raise UplinkError("bad_hello", f"bad hello: state_dim {hello.state_dim} and action_dim {hello.action_dim} "
                                   f"must be in 0..{MAX_DIM}")
    if not (math.isfinite(hello.control_hz) and 0.0 <= hello.control_hz <= MAX_CONTROL_HZ):
        raise UplinkError("bad_hello", f"bad hello: control_hz {hello.control_hz} must be in 0..{MAX_CONTROL_HZ:g}")
    if len(hello.cameras) > MAX_CAMERAS or len(set(hello.cameras)) != len(hello.cameras):
        raise UplinkError("bad_hello", f"bad hello: cameras {list(hello.cameras)[:MAX_CAMERAS + 1]} must be at most "
                                   f"{MAX_CAMERAS} distinct names")
    bad = [c for c in hello.cameras if not NAME.fullmatch(c)]
    if bad:
        raise UplinkError("bad_hello", f"bad hello: camera names {bad} must be 1-64 letters, digits, '_', '.' or '-'")


class Uplink:
    """Checks the messages of one stream after its hello; keeps the last observation's ``seq``."""

    def __init__(self, hello: agent_pb2.AgentHello) -> None:
        self.hello = hello
        self._cameras = tuple(hello.cameras)
        self._state_dim = int(hello.state_dim) or 14
        self._last_seq: int | None = None
        self._count = 1  # messages seen, the hello included

    def check(self, up: agent_pb2.AgentUp | Unparsable) -> agent_pb2.AgentUp:
        """``up`` if it is well-formed, else ``UplinkError`` naming message ``n`` of the stream and what is wrong."""
        self._count += 1
        if isinstance(up, Unparsable):
            raise UplinkError("unparsable", f"message {self._count} is {up.reason}")
        kind = up.WhichOneof("msg")
        where = f"message {self._count} ({kind or 'empty'})"
        if kind == "observation":
            self._observation(up.observation, where)
        elif kind == "report":
            _report(up.report, where)
        elif kind == "hello":
            raise UplinkError("second_hello", f"{where}: a stream carries one hello, first")
        else:
            raise UplinkError("empty", f"{where}: carries no hello, observation or report")
        return up

    def _observation(self, obs: common_pb2.Observation, where: str) -> None:
        if obs.robot_id != self.hello.robot_id:
            raise UplinkError("observation", f"{where}: robot_id {obs.robot_id!r} is not the hello's "
                                             f"{self.hello.robot_id!r}")
        if self._last_seq is not None and obs.seq <= self._last_seq:
            raise UplinkError("out_of_order", f"{where}: seq {obs.seq} after seq {self._last_seq}; observations "
                                              "must come in increasing seq")
        if not math.isfinite(obs.capture_time):
            raise UplinkError("observation", f"{where}: capture_time {obs.capture_time} is not finite")
        _check_epoch(obs.epoch_executing, "epoch_executing", where, "observation")
        try:
            codec.check_observation(obs, cameras=self._cameras, state_dim=self._state_dim)
        except codec.CodecError as e:
            raise UplinkError("observation", f"{where}, seq {obs.seq}: {e}") from None
        self._last_seq = int(obs.seq)


_REPORT_KINDS = {k: v for k, v in agent_pb2.AgentReport.Kind.items() if v != agent_pb2.AgentReport.KIND_UNSPECIFIED}


def _report(report: agent_pb2.AgentReport, where: str) -> None:
    if report.kind not in _REPORT_KINDS.values():
        raise UplinkError("report", f"{where}: report kind {report.kind} is not one of {sorted(_REPORT_KINDS)}")
    if len(report.detail) > MAX_DETAIL_CHARS:
        raise UplinkError("report", f"{where}: detail of {len(report.detail)} characters, at most {MAX_DETAIL_CHARS}")
    _check_epoch(report.epoch, "epoch", where, "report")
    stats = report.control
    if len(stats.periods) > MAX_PERIODS:
        raise UplinkError("report", f"{where}: {len(stats.periods)} control periods, at most {MAX_PERIODS}")
    if any(not (math.isfinite(p) and 0.0 <= p <= 3600.0) for p in stats.periods):
        raise UplinkError("report", f"{where}: control periods must be finite seconds in 0..3600")


def _check_epoch(epoch: int, field: str, where: str, reason: str) -> None:
    if epoch > MAX_EPOCH:
        raise UplinkError(reason, f"{where}: {field} {epoch} exceeds {MAX_EPOCH} (corrupt)")
