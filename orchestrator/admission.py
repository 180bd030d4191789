"""Who may open an ``AgentLink`` stream: an agent whose hello says who it is, one live stream per robot id.

A refusal names its reason on both sides: the agent gets a gRPC status with the message (``robot_agent.link``
logs it and backs off), the orchestrator logs it and counts it in ``trisystem_link_refusals_total{robot,reason}``.
A robot id is taken only while its stream is live: one silent for ``silence_s`` (an agent that died without closing
its connection, a network that dropped it) is replaced by the newcomer, so a robot that redials is not locked out.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass

import grpc

from orchestrator import metrics
from orchestrator.link import RobotLink
from trisystem.v1 import agent_pb2

log = logging.getLogger(__name__)

ROBOT_ID = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


@dataclass(frozen=True)
class Refusal:
    """Why an agent is refused: the status it gets, the metric's reason label, and the message both sides log."""

    code: grpc.StatusCode
    reason: str
    message: str


def hello_refusal(first: agent_pb2.AgentUp) -> Refusal | None:
    """A first message that is no hello, or a hello that does not say which robot it is, or says it wrongly."""
    hello = first.hello
    if first.WhichOneof("msg") != "hello":
        problem = "the first message on AgentLink must be a hello"
    elif not hello.robot_id:
        problem = "robot_id is empty"
    elif not ROBOT_ID.fullmatch(hello.robot_id):
        problem = f"robot_id {hello.robot_id!r} must be 1-64 letters, digits, '_', '.' or '-'"
    elif hello.action_dim < 0 or hello.state_dim < 0:
        problem = f"negative dimensions: state_dim {hello.state_dim}, action_dim {hello.action_dim}"
    else:
        return None
    return Refusal(grpc.StatusCode.INVALID_ARGUMENT, "bad_hello", f"bad hello: {problem}")


def duplicate_refusal(robot_id: str, links: Mapping[str, RobotLink], silence_s: float) -> Refusal | None:
    """Another live stream already holds ``robot_id``."""
    held = links.get(robot_id)
    if held is None or held.closed.is_set() or held.silent_for() >= silence_s:
        return None
    since = time.strftime("%H:%M:%S", time.localtime(held.connected_at))
    return Refusal(grpc.StatusCode.ALREADY_EXISTS, "duplicate_robot_id",
                   f"robot id {robot_id!r} is already connected (from {held.peer or 'an unknown peer'} since {since}); "
                   "each robot needs its own id (trisystem agent --robot-id)")


def record(refusal: Refusal, robot_id: str, peer: str) -> None:
    """Log and count a refusal. The robot label is the announced id only when it is a valid one (bounded labels)."""
    robot = robot_id if ROBOT_ID.fullmatch(robot_id) else ""
    log.warning("refused an agent from %s (robot id %r): %s", peer or "an unknown peer", robot_id, refusal.message)
    metrics.LINK_REFUSALS.labels(robot=robot, reason=refusal.reason).inc()
