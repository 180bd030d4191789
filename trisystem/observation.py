"""The observation every part passes around: camera frames, proprio state, and the twin's optional truth.

``PrivilegedTruth`` is what only a simulated twin knows. Oracle backends, metrics and tests may read it; a
learned model never does (``docs/architecture.md``, "Privileged truth").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ObjectPose:
    """An object's pose in the world frame: position (m) and quaternion (w, x, y, z)."""

    name: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclass(frozen=True)
class PrivilegedTruth:
    """What only a simulated twin knows. For oracles, metrics and tests; never for learned models."""

    scenario: str
    objects: tuple[ObjectPose, ...]
    subtask_in_progress: str = ""
    completed_subtasks: tuple[str, ...] = ()
    fallen_objects: tuple[str, ...] = ()
    task_success: bool = False
    sim_time: float = 0.0
    push_time: float | None = None  # sim time at which an external push (Fallen) began; None before it

    def pose(self, name: str) -> ObjectPose:
        """The pose of object ``name``; ``KeyError`` naming the known objects if absent."""
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no object {name!r}; known: {[o.name for o in self.objects]}")


@dataclass
class RobotObservation:
    """One observation: camera frames (H x W x 3 uint8 RGB), proprio state, optional twin truth."""

    images: dict[str, np.ndarray]
    state: np.ndarray  # (action_dim,) float32
    privileged: PrivilegedTruth | None = None
    extras: dict[str, float] = field(default_factory=dict)
