"""What the agent records of its own run: every tick it executed (``ActionLog`` of ``TickRecord``), every chunk's
arrival (``ChunkRecord``), every command and link change that moves its epoch floor or empties its buffer
(``LinkRecord``), every hold that began (``HoldRecord``), and the execute loop's measured periods (``LoopStats``,
sent up as ``CONTROL_STATS``).

The JSON-lines file of ``ActionLog`` holds them all, one object a line with its ``type`` (``tick``, ``chunk``,
``link``, ``hold``); times are ``time.monotonic()`` seconds, which on Linux every process of a host shares, so an
outside observer (``trisystem eval chaos``) can line them up with its own.
"""

from __future__ import annotations

import collections
import json
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trisystem.v1 import agent_pb2


@dataclass(frozen=True)
class TickRecord:
    """One execute-loop tick: what was commanded and from which plan epoch (``held``: no action was available)."""

    tick: int
    time: float  # monotonic seconds at the tick's start
    held: bool
    epoch: int  # epoch of the executed action; for a hold, the epoch last executed
    observation_seq: int
    index: int  # the action's index in its chunk (-1 for a hold)
    command: tuple[float, ...]
    clamped: bool

    def to_json(self) -> str:
        d = {"type": "tick", **self.__dict__}
        d["command"] = [round(c, 6) for c in self.command]
        return json.dumps(d)


@dataclass(frozen=True)
class ChunkRecord:
    """One chunk's arrival: its epoch, the observation it answers, how many of its actions had already elapsed
    (``skip``), and whether the buffer took it."""

    time: float
    epoch: int
    observation_seq: int
    skip: int
    accepted: bool
    reason: str = ""

    def to_json(self) -> str:
        return json.dumps({"type": "chunk", **self.__dict__})


@dataclass(frozen=True)
class LinkRecord:
    """A message from the orchestrator other than a chunk or a step (``flush``, ``reset``, ``start``, ``stop``), or
    the link coming ``up`` or being ``lost``; ``epoch``: the epoch a flush or reset raised the floor to."""

    time: float
    kind: str
    epoch: int = 0

    def to_json(self) -> str:
        return json.dumps({"type": "link", **self.__dict__})


@dataclass(frozen=True)
class HoldRecord:
    """A hold began: the buffer ran dry at ``dry_time`` for ``cause`` (``robot_agent.buffer.Dry``), and tick
    ``hold_tick``, which started at ``hold_time``, was the first to hold. ``last_tick`` executed the last action."""

    dry_time: float
    cause: str
    last_tick: int
    hold_tick: int
    hold_time: float
    epoch: int  # of the last executed action

    @property
    def delay(self) -> float:
        """Seconds from running dry to the first held tick's start."""
        return self.hold_time - self.dry_time

    def to_json(self) -> str:
        return json.dumps({"type": "hold", **self.__dict__})


class ActionLog:
    """Every tick the agent executed; thread-safe, with an optional JSON-lines file."""

    def __init__(self, capacity: int, path: Path | None = None) -> None:
        self._records: collections.deque[TickRecord] = collections.deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = path.open("a", buffering=1)

    def append(self, record: TickRecord) -> None:
        with self._lock:
            self._records.append(record)
            if self._file is not None:
                self._file.write(record.to_json() + "\n")

    def note(self, record: ChunkRecord | LinkRecord | HoldRecord) -> None:
        """Write a record other than a tick to the file (the agent keeps those in memory itself)."""
        with self._lock:
            if self._file is not None:
                self._file.write(record.to_json() + "\n")

    def records(self) -> list[TickRecord]:
        """A snapshot of the kept records, oldest first."""
        with self._lock:
            return list(self._records)

    def executed(self) -> list[TickRecord]:
        """Only the ticks that executed a buffered action."""
        return [r for r in self.records() if not r.held]

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


class LoopStats:
    """The execute loop's measured periods, overruns and hold count."""

    def __init__(self, keep: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._pending: list[float] = []
        self.periods: collections.deque[float] = collections.deque(maxlen=keep)
        self.ticks = 0
        self.overruns = 0
        self.held = 0
        self.executed = 0
        self._pending_overruns = 0
        self._pending_held = 0

    def record(self, period: float | None, *, overrun: bool, held: bool) -> None:
        with self._lock:
            self.ticks += 1
            if period is not None:
                self.periods.append(period)
                self._pending.append(period)
            if overrun:
                self.overruns += 1
                self._pending_overruns += 1
            if held:
                self.held += 1
                self._pending_held += 1
            else:
                self.executed += 1

    def drain(self) -> agent_pb2.ControlStats:
        """What was measured since the last drain, as the proto the orchestrator reads."""
        with self._lock:
            msg = agent_pb2.ControlStats(periods=self._pending, overruns=self._pending_overruns,
                                         held_ticks=self._pending_held, ticks_total=self.ticks,
                                         overruns_total=self.overruns, actions_executed_total=self.executed)
            self._pending = []
            self._pending_overruns = 0
            self._pending_held = 0
            return msg

    def summary(self, nominal: float) -> dict[str, float]:
        """Period statistics in seconds and the period error |T - nominal| quantiles."""
        with self._lock:
            p = np.asarray(self.periods, dtype=np.float64)
        if p.size == 0:
            return {"ticks": float(self.ticks), "overruns": float(self.overruns)}
        err = np.abs(p - nominal)
        return {"ticks": float(self.ticks), "overruns": float(self.overruns), "period_mean": float(p.mean()),
                "period_p50": float(np.percentile(p, 50)), "period_p99": float(np.percentile(p, 99)),
                "error_p50": float(np.percentile(err, 50)), "error_p99": float(np.percentile(err, 99)),
                "error_max": float(err.max())}
