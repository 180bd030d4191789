"""What the twin's oracle and scripted backends share: access to the privileged truth, and a warm-up input.

Only backends named oracle/scripted (``Card.reads_privileged``) may use this module; learned backends never read
privileged truth (``docs/architecture.md``, "Privileged truth").
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from robot_agent.twin.tableware import OBJECTS
from services.common.backend import Backend
from trisystem import vocabulary
from trisystem.observation import PrivilegedTruth, RobotObservation


class TwinBackend(Backend):
    """Base of the oracle/scripted backends: loads the task vocabulary (option ``task``), and on ``load`` builds a
    real twin observation that ``warmup`` runs the backend on."""

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self._warmup_obs: RobotObservation | None = None

    def load(self) -> None:
        self._warmup_obs = warmup_observation()  # builds the twin scene once

    @property
    def warmup_obs(self) -> RobotObservation:
        """The warm-up observation; ``load()`` first."""
        if self._warmup_obs is None:
            raise RuntimeError(f"{self.name}: load() before warmup()")
        return self._warmup_obs


# Poses further than this from the world origin are not the twin's table (it spans about a metre).
MAX_POSITION_M = 10.0
UNIT_TOLERANCE = 1e-3


def require_privileged(obs: RobotObservation, who: str) -> PrivilegedTruth:
    """The observation's privileged truth; ``ValueError`` (INVALID_ARGUMENT) if it has none, lacks one of the
    twin's objects, or gives a position off the table's scale or a quaternion that is not a unit one."""
    truth = obs.privileged
    if truth is None:
        raise ValueError(f"observation has no privileged block; the {who} reads the twin's privileged truth "
                         "(only a simulated twin sends it)")
    names = {o.name for o in truth.objects}
    missing = [n for n in OBJECTS if n not in names]
    if missing:
        raise ValueError(f"privileged truth lacks objects {missing}; the {who} needs {list(OBJECTS)}")
    for o in truth.objects:
        if np.abs(o.position).max() > MAX_POSITION_M:
            raise ValueError(f"privileged object {o.name!r}: position {o.position} is more than {MAX_POSITION_M} m "
                             "from the origin")
        norm = float(np.linalg.norm(o.quaternion))
        if abs(norm - 1.0) > UNIT_TOLERANCE:
            raise ValueError(f"privileged object {o.name!r}: quaternion {o.quaternion} has norm {norm:.6g}, "
                             "a unit quaternion expected")
    return truth


def warmup_observation(scenario: str = "ordered", seed: int = 0) -> RobotObservation:
    """A real twin observation (no rendering: oracles ignore the frames) of ``scenario``'s seeded layout."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig

    env = TablewareEnv(TwinConfig(render=False))
    try:
        return env.reset(scenario, seed)
    finally:
        env.close()
