"""The ``faulty`` Cerebellum: a test double, named as such, that behaves like a broken model.

Every chunk holds the observed pose, except for the fault of its turn: option ``faults`` lists them and the backend
cycles through the list, one per chunk (``none,limits,speed,nan`` gives a good chunk, then an out-of-limit one, an
over-speed one, a NaN one, then again). It reads only the proprio state, so it works with any robot.

- ``none``: hold the observed pose;
- ``limits``: every target ``magnitude`` rad beyond the pose, far outside any joint range;
- ``speed``: consecutive targets alternate by ``magnitude`` rad, far above any joint speed;
- ``nan`` / ``inf``: one target NaN / inf;
- ``shape``: one column too many; ``rows``: one row short of the horizon asked.

The wire epoch is not the backend's to choose (the server echoes the request's), so a wrong epoch cannot come from
here; the orchestrator drops chunks of another epoch and the agent refuses stale ones on its own.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from services.cerebellum.backend import DEFAULT_HORIZON, MAX_HORIZON, CerebellumBackend
from services.common.backend import BackendOptions, Card
from trisystem import vocabulary
from trisystem.observation import RobotObservation

FAULTS = ("none", "limits", "speed", "nan", "inf", "shape", "rows")


@dataclass(frozen=True)
class FaultyOptions(BackendOptions):
    faults: str = "none,limits,speed,nan"  # comma-separated, cycled one per chunk
    magnitude: float = 10.0  # rad: how far a limits target lies, how far a speed target jumps
    horizon: int = DEFAULT_HORIZON

    def __post_init__(self) -> None:
        unknown = [f for f in self.fault_list if f not in FAULTS]
        if unknown or not self.fault_list:
            raise ValueError(f"option faults={self.faults!r}: choose from {list(FAULTS)}")
        if not 1 <= self.horizon <= MAX_HORIZON or not self.magnitude > 0:
            raise ValueError(f"options horizon={self.horizon} (1..{MAX_HORIZON}) and magnitude={self.magnitude} "
                             "(> 0) out of range")

    @property
    def fault_list(self) -> tuple[str, ...]:
        return tuple(f.strip() for f in self.faults.split(",") if f.strip())


class FaultyCerebellum(CerebellumBackend):
    """Holds the observed pose, with the next fault of ``faults`` in each chunk; ``served`` counts chunks."""

    name = "faulty"
    Options = FaultyOptions
    options: FaultyOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self.served = 0

    def load(self) -> None:
        pass

    def warmup(self) -> None:
        self.act(RobotObservation(images={}, state=np.zeros(14, np.float32)), self.vocab.subtasks[0].text, 1)
        self.served = 0  # the first real chunk gets the first fault

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), horizon=self.options.horizon, task=self.vocab.task,
                    extra={"faults": ",".join(self.options.fault_list), "magnitude": str(self.options.magnitude)})

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        faults = self.options.fault_list
        fault = faults[self.served % len(faults)]
        self.served += 1
        chunk = np.tile(np.asarray(obs.state, np.float32), (horizon, 1))
        m = np.float32(self.options.magnitude)
        if fault == "limits":
            chunk += np.where(np.arange(chunk.shape[1]) % 2, m, -m).astype(np.float32)
        elif fault == "speed":
            chunk[1::2] += m
        elif fault in ("nan", "inf"):
            chunk[horizon // 2, 0] = np.nan if fault == "nan" else np.inf
        elif fault == "shape":
            chunk = np.zeros((horizon, chunk.shape[1] + 1), np.float32)
        elif fault == "rows":
            chunk = chunk[:-1]
        return chunk
