"""The last line of defence before the motors: validate, then clamp to joint limits and a maximum joint speed.

An action of the wrong size, or with NaN or inf, is refused outright (``ActionRejected``): the agent holds and
reports it. A finite action of the right size is never refused, only clamped: into ``[lower, upper]`` and to
at most ``max_speed * dt`` away from the previous command per joint.

Commands are float32. The limits are rounded inward to float32 and a clamped command is rounded toward the
previous one, so both bounds hold exactly for the float32 numbers the robot receives, not only before rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_agent.robot import RobotSpec


class ActionRejected(ValueError):
    """An action the robot must not execute; the message says why, ``reason`` is the metric label ("shape",
    "non_finite", "malformed")."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Clamped:
    """A command after clamping, and which limit changed it."""

    command: np.ndarray
    joint_limited: bool
    speed_limited: bool

    @property
    def limited(self) -> bool:
        return self.joint_limited or self.speed_limited


def _inward(limit: np.ndarray, toward: float) -> np.ndarray:
    """``limit`` as float32 values, each rounded toward ``toward`` (+inf for a lower limit) where float32 cannot
    hold it exactly."""
    rounded = limit.astype(np.float32)
    outside = rounded < limit if toward > 0 else rounded > limit
    return np.where(outside, np.nextafter(rounded, np.float32(toward)), rounded).astype(np.float64)


class SafetyFilter:
    """Checks and clamps joint-position targets for one robot."""

    def __init__(self, spec: RobotSpec, dt: float | None = None) -> None:
        self.spec = spec
        self.dt = float(dt if dt is not None else 1.0 / spec.control_hz)
        lower = np.asarray(spec.lower, dtype=np.float64)
        upper = np.asarray(spec.upper, dtype=np.float64)
        self._step = np.asarray(spec.max_speed, dtype=np.float64) * self.dt
        n = spec.action_dim
        for name, a in (("lower", lower), ("upper", upper), ("max_speed", self._step)):
            if a.shape != (n,):
                raise ValueError(f"robot spec {name} has shape {a.shape}, ({n},) expected")
        if (lower > upper).any():
            raise ValueError("robot spec has a joint whose lower limit exceeds its upper limit")
        if (self._step <= 0).any():
            raise ValueError("robot spec max_speed must be positive for every joint")
        self._lower, self._upper = _inward(lower, np.inf), _inward(upper, -np.inf)
        if (self._lower > self._upper).any():
            raise ValueError("robot spec has a joint whose range is narrower than float32 resolution")

    @property
    def lower(self) -> np.ndarray:
        """The lower joint limits every command respects (float32 values)."""
        return self._lower.copy()

    @property
    def upper(self) -> np.ndarray:
        """The upper joint limits every command respects (float32 values)."""
        return self._upper.copy()

    @property
    def step(self) -> np.ndarray:
        """The most a command moves per joint in one control period."""
        return self._step.copy()

    def validate(self, action: np.ndarray, what: str = "action") -> np.ndarray:
        """The action as a float64 vector; ``ActionRejected`` if its size is wrong or it holds NaN/inf."""
        a = np.asarray(action)
        if a.dtype.kind not in "fiu":
            raise ActionRejected(f"{what}: dtype {a.dtype} is not numeric", "malformed")
        if a.shape != (self.spec.action_dim,):
            raise ActionRejected(f"{what}: shape {a.shape}, ({self.spec.action_dim},) expected", "shape")
        a = a.astype(np.float64)
        bad = ~np.isfinite(a)
        if bad.any():
            joints = [self.spec.joint_names[i] for i in np.flatnonzero(bad)]
            raise ActionRejected(f"{what}: NaN or inf at joints {joints}", "non_finite")
        return a

    def validate_chunk(self, actions: np.ndarray) -> np.ndarray:
        """Check a whole (H, action_dim) chunk; ``ActionRejected`` naming the first bad row."""
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[1] != self.spec.action_dim or a.shape[0] == 0:
            raise ActionRejected(f"chunk: shape {a.shape}, (H>0, {self.spec.action_dim}) expected", "shape")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            row = int(np.flatnonzero(~finite)[0])
            self.validate(a[row], what=f"chunk row {row}")
        return a

    def clamp(self, action: np.ndarray, previous: np.ndarray) -> Clamped:
        """Clamp a validated action into the joint limits and within one control period's reach of ``previous``."""
        a = self.validate(action)
        prev = np.asarray(previous, dtype=np.float32).astype(np.float64)
        limited = np.clip(a, self._lower, self._upper)
        # Between the limited target and ``previous``: a pose measured outside the limits is left at speed, not jumped.
        out = np.clip(limited, prev - self._step, prev + self._step)
        command = out.astype(np.float32)
        # Rounding to float32 may step past a bound; every value between ``out`` and ``previous`` respects both.
        overshoot = np.abs(command.astype(np.float64) - prev) > np.abs(out - prev)
        command = np.where(overshoot, np.nextafter(command, prev.astype(np.float32)), command)
        return Clamped(command, bool(np.any(np.abs(limited - a) > 1e-9)), bool(np.any(np.abs(out - limited) > 1e-9)))

    def clip_to_limits(self, state: np.ndarray) -> np.ndarray:
        """A measured pose clipped into the joint limits (the hold target must itself be a legal command)."""
        return np.clip(np.asarray(state, dtype=np.float64), self._lower, self._upper).astype(np.float32)
