"""The orchestrator's control API types, for the REST panel and scripts (stable; extend, do not break).

The ``orchestrator.service.Orchestrator`` object (running in the asyncio loop of the orchestrator process) offers:

- ``await orch.start_task(TaskRequest(...)) -> str``: start an episode on a connected robot; returns the task id.
  Raises ``UnknownRobot`` (no agent with that id is connected), ``RobotBusy`` (a task is already running on it),
  ``ValueError`` (bad request: empty instruction, negative seed, bad time limit, unknown mode).
- ``await orch.stop_task(task_id) -> TaskStatus``: stop a task (the robot holds); a finished task is returned as it
  is. Raises ``UnknownTask``.
- ``orch.tasks() -> list[TaskStatus]`` (newest first), ``orch.task(task_id) -> TaskStatus`` (``UnknownTask``). Tasks
  persist in ``<home>/runs/tasks.sqlite3`` (``orchestrator.store``): after a restart, the tasks of earlier runs are
  listed too, and one that was running when the orchestrator died reads ``interrupted``.
- ``orch.robots() -> list[RobotInfo]``: the connected agents.
- ``orch.latest_frame(robot) -> bytes | None``: the latest head-camera (``cam_high``) frame as JPEG, None if the robot
  has sent none (``UnknownRobot`` if not connected).
- ``orch.subscribe(task_id=None, after=None)``: an async iterator of event dicts (for server-sent events), every
  event of every task or only of one: ``{"type": ..., "task": id, "robot": ..., "seq": n, "t": seconds since the task
  started, ...}`` (``seq`` numbers a task's events from 1; with ``after``, the events ``TaskStatus.events`` still keeps
  with ``seq > after`` come first, so a client that read a snapshot misses none of those), the
  same records as the run's ``trace.jsonl`` (``orchestrator.recorder`` lists their fields): ``task`` (state
  changes: ``state``, ``reason``), ``episode_start`` / ``episode_end`` (``outcome``, ``twin_success``), ``verdict``
  (``kind``, ``value``, ``epoch``, ``subtask``, ``latency``, ``dropped``), ``trigger`` (``trigger``, ``memory``,
  ``reset``), ``brain`` (``reason``, ``memory``, ``subtask``, ``latency``), ``chunk`` (``epoch``, ``executed``,
  ``reason`` when discarded), ``flush``, ``reset`` / ``reset_done``, ``hold`` / ``resume`` (a model server failed /
  answers again), ``rpc_error``, ``report`` (from the agent). Without ``task_id`` also ``robot`` events
  (``connected`` true/false, no ``task``). A slow subscriber loses its oldest events, never blocks the orchestrator.
- ``orch.health() -> dict``: for ``/api/health``.

``TaskStatus`` objects are snapshots (copies); they do not change after they are returned.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from orchestrator.scheduler import Mode
from trisystem import defaults

__all__ = ["Mode", "TaskRequest", "TaskStatus", "TaskState", "RobotInfo", "RobotBusy", "UnknownRobot",
           "UnknownTask", "TERMINAL_STATES"]

TaskState = Literal["pending", "running", "succeeded", "failed", "stopped", "timeout", "degraded", "interrupted"]
# A task in one of these states is over; "degraded" is live (a model server is failing, the robot holds) and is also
# the outcome of an episode that ran out of time while degraded. "interrupted": the orchestrator died while the task
# ran (a restarted orchestrator reports it so, see ``orchestrator.store``).
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "stopped", "timeout", "interrupted"})


class UnknownRobot(KeyError):
    """No agent with this robot id is connected."""


class UnknownTask(KeyError):
    """No task with this id."""


class RobotBusy(RuntimeError):
    """The robot already runs a task."""


@dataclass(frozen=True)
class TaskRequest:
    """One episode to run. ``scenario`` and ``seed`` lay out the twin (a hardware agent ignores them).
    ``time_limit_s`` None means the orchestrator's default."""

    instruction: str
    mode: Mode = Mode.TRI
    robot: str = defaults.ROBOT_ID
    scenario: str = "ordered"
    seed: int = 0
    time_limit_s: float | None = None

    def __post_init__(self) -> None:
        if not self.instruction or not self.instruction.strip():
            raise ValueError("instruction is empty")
        object.__setattr__(self, "mode", Mode(self.mode))
        if not self.robot:
            raise ValueError("robot is empty")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {self.seed}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise ValueError(f"time_limit_s must be > 0, got {self.time_limit_s}")


@dataclass
class TaskStatus:
    """What a task is doing or how it ended. Times are UNIX seconds; ``run_dir`` holds trace.jsonl and
    summary.json; ``twin_success`` is the twin's privileged truth at the end (None on hardware / not yet)."""

    id: str
    robot: str
    instruction: str
    mode: Mode
    scenario: str
    seed: int
    state: TaskState = "pending"
    current_subtask: str | None = None
    critic_value: float | None = None
    epoch: int = 0
    brain_calls: dict[str, int] = field(default_factory=dict)
    preemptions: dict[str, int] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    started_at: float | None = None
    ended_at: float | None = None
    run_dir: str | None = None
    twin_success: bool | None = None
    reason: str = ""  # why it ended, or why it is degraded

    @property
    def done(self) -> bool:
        return self.state in TERMINAL_STATES or (self.state == "degraded" and self.ended_at is not None)


@dataclass(frozen=True)
class RobotInfo:
    """A connected agent, as its hello described it."""

    id: str
    kind: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    control_hz: float
    connected_at: float
    task: str | None  # the running task's id, if any
    peer: str = ""
