"""Pydantic schemas of the control panel's REST API (they are what the published OpenAPI document shows).

Enumerations come from their owners: modes from the scheduler, scenarios and the default instruction from the task
file (``trisystem.vocabulary``), so a bad value gets a 422 that lists the valid ones.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints, WithJsonSchema

from orchestrator.tasks import Mode, RobotInfo, TaskRequest, TaskState, TaskStatus
from trisystem import vocabulary

SCENARIOS = vocabulary.load().scenarios


def _known_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    return name


# A twin scenario (paper §4.1); a hardware agent ignores it. The OpenAPI document lists the valid names.
Scenario = Annotated[str, AfterValidator(_known_scenario),
                     WithJsonSchema({"type": "string", "enum": list(SCENARIOS)})]

# Robot ids and task ids are short tokens; anything else in a path is a 404 or 422, never a lookup of odd strings.
RobotId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")]
Instruction = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=500)]


def default_instruction() -> str:
    """The task vocabulary's global instruction (what the Brain and the single-system baseline receive)."""
    return vocabulary.load().instruction


class TaskCreate(BaseModel):
    """``POST /api/tasks``: one episode to run on a connected robot."""

    model_config = ConfigDict(extra="forbid")

    instruction: Instruction = Field(default_factory=default_instruction,
                                     description="global task instruction; default: the vocabulary's")
    mode: Mode = Field(Mode.TRI, description="tri: the paper's Tri-System; dual / single: its baselines")
    robot: RobotId = Field(description="id of a connected robot agent (see GET /api/robots)")
    scenario: Scenario = Field(SCENARIOS[0], description="twin layout (ignored on hardware)")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="twin layout seed")
    time_limit_s: float | None = Field(None, gt=0, le=24 * 3600,
                                       description="episode time limit in seconds; default: the orchestrator's")

    def to_request(self) -> TaskRequest:
        """The orchestrator's request type."""
        return TaskRequest(instruction=self.instruction, mode=self.mode, robot=self.robot,
                           scenario=self.scenario, seed=self.seed, time_limit_s=self.time_limit_s)


class TaskCreated(BaseModel):
    """The id of a started task."""

    id: str


class TaskOut(BaseModel):
    """A snapshot of one task: what it is doing, or how it ended."""

    id: str
    robot: str
    instruction: str
    mode: Mode
    scenario: str
    seed: int
    state: TaskState
    done: bool = Field(description="the task is over (its state will not change)")
    current_subtask: str | None
    critic_value: float | None = Field(description="latest Critic value V_t in [-1, 0]")
    epoch: int
    brain_calls: dict[str, int] = Field(description="Brain calls by reason: start, completed, anomaly, ...")
    preemptions: dict[str, int] = Field(description="preemptions by trigger")
    events: list[dict[str, Any]] = Field(description="recent events, oldest first")
    started_at: float | None = Field(description="UNIX seconds")
    ended_at: float | None = Field(description="UNIX seconds")
    run_dir: str | None = Field(description="where trace.jsonl and summary.json are written")
    twin_success: bool | None = Field(description="the twin's privileged truth at the end; None on hardware")
    reason: str = Field(description="why it ended, or why it is degraded")

    @classmethod
    def of(cls, status: TaskStatus) -> TaskOut:
        """From the orchestrator's snapshot."""
        fields = {f.name: getattr(status, f.name) for f in dataclasses.fields(status)}
        fields["events"] = [finite(e) for e in status.events]
        fields["critic_value"] = finite(status.critic_value)
        return cls(done=status.done, **fields)


class RobotOut(BaseModel):
    """A connected robot agent."""

    id: str
    kind: str
    cameras: list[str]
    state_dim: int
    action_dim: int
    control_hz: float
    connected_at: float = Field(description="UNIX seconds")
    task: str | None = Field(description="id of the task it runs, if any")
    peer: str

    @classmethod
    def of(cls, info: RobotInfo) -> RobotOut:
        """From the orchestrator's description."""
        return cls(**{f.name: getattr(info, f.name) for f in dataclasses.fields(info)})


class Options(BaseModel):
    """What the page offers in its selectors."""

    modes: list[Mode]
    scenarios: list[str]
    instruction: str
    tau_succ: float = Field(description="default completion threshold of the Critic value")


class Problem(BaseModel):
    """An error: what was wrong."""

    detail: str


def finite(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by None, recursively (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
