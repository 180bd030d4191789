"""Who may open an ``AgentLink`` stream: an agent whose hello says who it is, one live stream per robot id.

A refusal names its reason on both sides: the agent gets a gRPC status with the message (``robot_agent.link``
logs it and backs off), the orchestrator logs it and counts it in ``trisystem_link_refusals_total{robot,reason}``.
A stream that later sends a malformed message (``orchestrator.uplink``) ends the same way.
A robot id is taken only while its stream is live: one silent for ``silence_s`` (an agent that died without closing
its connection, a network that dropped it) is replaced by the newcomer, so a robot that redials is not locked out.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass

import grpc

from orchestrator import metrics
from orchestrator.link import RobotLink
from orchestrator.uplink import NAME, UplinkError
from trisystem.wire import status_details

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Refusal:
    """Why an agent is refused: the status it gets, the metric's reason label, and the message both sides log."""

    code: grpc.StatusCode
    reason: str
    message: str


def malformed(error: UplinkError) -> Refusal:
    """The refusal of a stream over a malformed message."""
    return Refusal(grpc.StatusCode.INVALID_ARGUMENT, error.reason, str(error))


def duplicate_refusal(robot_id: str, links: Mapping[str, RobotLink], silence_s: float) -> Refusal | None:
    """Another live stream already holds ``robot_id``."""
    held = links.get(robot_id)
    if held is None or held.closed.is_set() or held.silent_for() >= silence_s:
        return None
    since = time.strftime("%H:%M:%S", time.localtime(held.connected_at))
    return Refusal(grpc.StatusCode.ALREADY_EXISTS, "duplicate_robot_id",
                   f"robot id {robot_id!r} is already connected (from {held.peer or 'an unknown peer'} since {since}); "
                   "each robot needs its own id (trisystem agent --robot-id)")


def refuse(context: grpc.aio.ServicerContext, refusal: Refusal, robot_id: str, peer: str) -> None:
    """Log and count ``refusal`` and make the stream end with its status. The status is set, not raised with
    ``context.abort``: that exception's traceback cycle kept the refused messages alive until a full garbage
    collection. The robot label is the announced id only when it is a valid one (bounded labels)."""
    robot = robot_id if NAME.fullmatch(robot_id) else ""
    log.warning("refused an agent from %s (robot id %r): %s", peer or "an unknown peer", robot_id,
                status_details(refusal.message))
    metrics.LINK_REFUSALS.labels(robot=robot, reason=refusal.reason).inc()
    context.set_code(refusal.code)
    context.set_details(status_details(refusal.message))
