"""Validation of incoming requests shared by the three servers.

Everything here raises ``RequestError`` (a ``ValueError``) whose message names the problem; the bootstrap
answers it with INVALID_ARGUMENT. Decoding itself is ``trisystem.codec``'s job.
"""

from __future__ import annotations

from services.common.backend import Card
from trisystem.codec import frames_by_camera, observation_from_proto
from trisystem.observation import RobotObservation
from trisystem.v1 import common_pb2
from trisystem.views import CAMERAS
from trisystem.vocabulary import Vocabulary


class RequestError(ValueError):
    """A malformed request; the text says what was wrong."""


def decode_observation(request: object, card: Card, robot_cameras: tuple[str, ...] = CAMERAS
                       ) -> RobotObservation:
    """The request's ``observation`` field, decoded and checked: only the robot's cameras, every camera the
    backend reads (``card.cameras``) present, frames of ``card.image_size``, a finite state of ``card.state_dim``."""
    if not request.HasField("observation"):  # type: ignore[attr-defined]
        raise RequestError("request has no observation")
    msg: common_pb2.Observation = request.observation  # type: ignore[attr-defined]
    known = tuple(dict.fromkeys(robot_cameras + tuple(card.cameras)))
    obs = observation_from_proto(msg, cameras=known, state_dim=card.state_dim, image_size=card.image_size or None)
    frames_by_camera(obs.images, card.cameras)
    return obs


def check_subtask(text: str, vocab: Vocabulary, *, allow_instruction: bool = False) -> str:
    """``text`` if it is a subtask of the vocabulary (either phrasing); with ``allow_instruction`` the task's
    global instruction is accepted too (the paper's single-system baseline sends it to the Cerebellum)."""
    if not text.strip():
        raise RequestError("subtask is empty")
    if allow_instruction and text == vocab.instruction:
        return text
    if text == vocab.terminal:
        raise RequestError(f"subtask {text!r} is the terminal string of {vocab.task}; there is nothing to do")
    try:
        vocab.get(text)
    except KeyError:
        raise RequestError(f"subtask {text!r} is not in the {vocab.task} vocabulary") from None
    return text


def check_instruction(text: str) -> str:
    """``text`` if it is not blank; whether a backend understands it is the backend's call."""
    if not text.strip():
        raise RequestError("instruction is empty")
    return text


def memory_strings(vocab: Vocabulary) -> tuple[str, ...]:
    """Every value the short-term memory m may take besides "" (None): "<g> completed" for each subtask,
    "accident happened", "stagnation timeout"."""
    completed = tuple(vocab.completed(s.text) for s in vocab.subtasks + vocab.arm_explicit)
    return (*completed, vocab.memory_accident, vocab.memory_stagnation)


def check_memory(text: str, vocab: Vocabulary) -> str:
    """``text`` if it is "" or one of ``memory_strings``."""
    if text and text not in memory_strings(vocab):
        raise RequestError(f"memory {text!r} is not one of the {vocab.task} memory strings "
                           f"('<subtask> completed', {vocab.memory_accident!r}, {vocab.memory_stagnation!r})")
    return text
