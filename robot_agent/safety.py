"""The last line of defence before the motors: validate, then clamp to joint limits and a maximum joint speed.

An action of the wrong size, or with NaN or inf, is refused outright (``ActionRejected``): the agent holds and
reports it. A finite action of the right size is never refused, only clamped: into ``[lower, upper]`` and to
at most ``max_speed * dt`` away from the previous command per joint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_agent.robot import RobotSpec


class ActionRejected(ValueError):
    """An action the robot must not execute; the message says why."""


@dataclass(frozen=True)
class Clamped:
    """A command after clamping, and whether clamping changed it."""

    command: np.ndarray
    limited: bool


class SafetyFilter:
    """Checks and clamps joint-position targets for one robot."""

    def __init__(self, spec: RobotSpec, dt: float | None = None) -> None:
        self.spec = spec
        self.dt = float(dt if dt is not None else 1.0 / spec.control_hz)
        self._lower = np.asarray(spec.lower, dtype=np.float64)
        self._upper = np.asarray(spec.upper, dtype=np.float64)
        self._step = np.asarray(spec.max_speed, dtype=np.float64) * self.dt
        n = spec.action_dim
        for name, a in (("lower", self._lower), ("upper", self._upper), ("max_speed", self._step)):
            if a.shape != (n,):
                raise ValueError(f"robot spec {name} has shape {a.shape}, ({n},) expected")
        if (self._lower > self._upper).any():
            raise ValueError("robot spec has a joint whose lower limit exceeds its upper limit")
        if (self._step <= 0).any():
            raise ValueError("robot spec max_speed must be positive for every joint")

    def validate(self, action: np.ndarray, what: str = "action") -> np.ndarray:
        """The action as a float64 vector; ``ActionRejected`` if its size is wrong or it holds NaN/inf."""
        a = np.asarray(action)
        if a.dtype.kind not in "fiu":
            raise ActionRejected(f"{what}: dtype {a.dtype} is not numeric")
        if a.shape != (self.spec.action_dim,):
            raise ActionRejected(f"{what}: shape {a.shape}, ({self.spec.action_dim},) expected")
        a = a.astype(np.float64)
        bad = ~np.isfinite(a)
        if bad.any():
            joints = [self.spec.joint_names[i] for i in np.flatnonzero(bad)]
            raise ActionRejected(f"{what}: NaN or inf at joints {joints}")
        return a

    def validate_chunk(self, actions: np.ndarray) -> np.ndarray:
        """Check a whole (H, action_dim) chunk; ``ActionRejected`` naming the first bad row."""
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[1] != self.spec.action_dim or a.shape[0] == 0:
            raise ActionRejected(f"chunk: shape {a.shape}, (H>0, {self.spec.action_dim}) expected")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            row = int(np.flatnonzero(~finite)[0])
            self.validate(a[row], what=f"chunk row {row}")
        return a

    def clamp(self, action: np.ndarray, previous: np.ndarray) -> Clamped:
        """Clamp a validated action into the joint limits and within one control period's reach of ``previous``."""
        a = self.validate(action)
        prev = np.asarray(previous, dtype=np.float64)
        out = np.clip(a, self._lower, self._upper)
        # Between the limited target and ``previous``: a pose measured outside the limits is left at speed, not jumped.
        out = np.clip(out, prev - self._step, prev + self._step)
        return Clamped(out.astype(np.float32), bool(np.any(np.abs(out - a) > 1e-9)))

    def clip_to_limits(self, state: np.ndarray) -> np.ndarray:
        """A measured pose clipped into the joint limits (the hold target must itself be a legal command)."""
        return np.clip(np.asarray(state, dtype=np.float64), self._lower, self._upper).astype(np.float32)
