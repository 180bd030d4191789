"""The small interface every robot implements: the twin, and hardware drivers.

A hardware driver subclasses ``Robot`` in ``robot_agent/hardware/<name>.py``: ``observe`` reads the three
cameras and the joint encoders, ``apply_action`` sends one 14-D joint-position target, ``reset_to_home``
moves (slowly) to ``spec.home``. It never sets ``privileged``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from trisystem.observation import RobotObservation


@dataclass(frozen=True)
class RobotSpec:
    """The robot description the runtime relies on: joint limits, home pose, speed limits, cameras."""

    joint_names: tuple[str, ...]
    lower: np.ndarray  # (action_dim,) joint-position lower limits (gripper normalized to [0, 1])
    upper: np.ndarray
    home: np.ndarray
    max_speed: np.ndarray  # per joint, units per second
    cameras: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    image_size: int = 224
    control_hz: float = 20.0

    @property
    def action_dim(self) -> int:
        return len(self.joint_names)


class Robot(abc.ABC):
    """A robot the agent can drive. Implementations must allow ``observe`` from a capture thread while
    the control thread calls ``apply_action``."""

    spec: RobotSpec

    @abc.abstractmethod
    def observe(self) -> RobotObservation:
        """Capture the cameras and read proprioception."""

    @abc.abstractmethod
    def apply_action(self, action: np.ndarray) -> None:
        """Command one joint-position target of shape ``(action_dim,)``; the twin advances one control period."""

    @abc.abstractmethod
    def reset_to_home(self) -> None:
        """Move back to ``spec.home`` (the stagnation rule's physical reset)."""

    @abc.abstractmethod
    def start_episode(self, scenario: str, seed: int) -> None:
        """Lay out a new episode (twin) or wait for the operator to set the scene (hardware)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release cameras, renderers and connections."""
