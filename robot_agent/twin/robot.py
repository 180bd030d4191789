"""The twin behind the agent's ``Robot`` interface, safe to observe from a capture thread while another thread
applies actions."""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from robot_agent.robot import Robot
from robot_agent.twin.cell import validate_action
from robot_agent.twin.env import TablewareEnv, TwinConfig
from trisystem.observation import RobotObservation

HOME_SPEED_FRACTION = 0.25  # reset_to_home moves at this fraction of the spec's max joint speed
HOME_TOLERANCE = 1e-3


def reset_path(current: np.ndarray, home: np.ndarray, max_speed: np.ndarray | float,
               control_hz: float) -> list[np.ndarray]:
    """The joint targets of a reset to ``home`` from ``current``, one per control period: linear in joint space at
    ``HOME_SPEED_FRACTION`` of the top speed (empty when already there)."""
    step = max_speed * HOME_SPEED_FRACTION / control_hz
    path: list[np.ndarray] = []
    q = np.asarray(current, dtype=np.float64)
    while np.abs(home - q).max() > HOME_TOLERANCE:
        q = q + np.clip(home - q, -step, step)
        path.append(q)
    return path


class TwinRobot(Robot):
    """A ``TablewareEnv`` as a robot: ``apply_action`` advances the simulation by one control period.

    One lock serialises every access to the simulation, so ``observe`` from a capture thread never sees a
    half-stepped state. Rendering (≈20 ms for three cameras) happens outside it, from a copy of the state taken
    under it, so the 20 Hz execute loop never waits for the cameras.
    """

    def __init__(self, config: TwinConfig | None = None, scenario: str = "ordered", seed: int = 0) -> None:
        self._lock = threading.Lock()
        self.env = TablewareEnv(config)
        self.spec = self.env.spec
        # One GL context: whatever renders holds this lock, always taken before ``_lock``.
        self._render_lock = threading.Lock()
        self._render_data = mujoco.MjData(self.env.model)
        self._closed = False
        self.env.reset(scenario, seed)
        self._command = self.env.state().astype(np.float64)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the twin robot is closed")

    def observe(self) -> RobotObservation:
        """Camera frames, proprio state and (twin only) privileged truth."""
        with self._render_lock:
            with self._lock:
                self._check_open()
                state, truth = self.env.state(), self.env.truth()
                if self.env.config.render:
                    mujoco.mj_copyData(self._render_data, self.env.model, self.env.data)
            images = self.env.render(self._render_data) if self.env.config.render else {}
        return RobotObservation(images=images, state=state, privileged=truth)

    def apply_action(self, action: np.ndarray) -> None:
        """Command one joint-position target (14,) and advance one control period; ``ValueError`` (nothing
        changes) for a wrong shape, NaN or inf."""
        a = validate_action(action, self.spec)
        with self._lock:
            self._check_open()
            self.env.step(a)
            self._command = np.clip(a, self.spec.lower, self.spec.upper)

    def reset_to_home(self) -> None:
        """Move smoothly (bounded joint speed, linear in joint space) back to ``spec.home``."""
        with self._lock:
            self._check_open()
            current = self.env.state().astype(np.float64)
            path = reset_path(current, self.spec.home, self.spec.max_speed, self.spec.control_hz)
            for target in path:
                self.env.step(target)
            self._command = path[-1] if path else current

    def start_episode(self, scenario: str, seed: int) -> None:
        """Lay out ``scenario``'s layout for ``seed`` with the arms at home."""
        # reset renders its first observation: it must not share the GL context with a capture in progress
        with self._render_lock, self._lock:
            self._check_open()
            self.env.reset(scenario, seed)
            self._command = self.env.state().astype(np.float64)

    @property
    def last_command(self) -> np.ndarray:
        """The last joint-position target applied."""
        with self._lock:
            return self._command.copy()

    def close(self) -> None:
        """Free the renderer; later calls raise ``RuntimeError``."""
        with self._render_lock, self._lock:
            if not self._closed:
                self.env.close()
                self._closed = True
