"""What an episode counts as it runs, and the ``summary.json`` made of it at the end."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from orchestrator.link import RobotLink
from orchestrator.scheduler import Scheduler
from orchestrator.tasks import TaskStatus
from trisystem.v1 import common_pb2


def sim_time(obs: common_pb2.Observation | None) -> float | None:
    """The twin's simulation time of an observation (seconds since the episode start); None off the twin."""
    return float(obs.privileged.sim_time) if obs is not None and obs.HasField("privileged") else None


@dataclass
class EpisodeTally:
    """The session's counters: subtasks named, chunks and actions sent or discarded, Critic answers, degradations."""

    subtasks: list[str] = field(default_factory=list)
    chunks_sent: int = 0
    actions_sent: int = 0
    chunks_discarded: dict[str, int] = field(default_factory=dict)
    critic_evaluations: int = 0
    verdicts_dropped: int = 0
    critic_frames_skipped: int = 0  # frames that arrived while the Critic was busy with an earlier one (wall clock)
    no_plans: int = 0  # Brain answers refused as no plan
    degraded: list[dict[str, Any]] = field(default_factory=list)
    twin_seen: tuple[tuple[str, ...], tuple[str, ...], bool, float | None] | None = None
    scene_ready: bool = False  # the robot reported this episode's scene laid out
    success_since: float | None = None  # the twin's time since which it shows the task done (None: not done)

    def twin_change(self, truth: common_pb2.PrivilegedTruth) -> dict[str, Any] | None:
        """The twin's own account when it changed since the last observation (goals met, objects fallen, task
        success, when a push began), as a ``twin`` trace record's fields; None when nothing changed, or before this
        episode's scene (an observation of the previous one can still arrive)."""
        push = truth.push_time if truth.HasField("push_time") else None
        seen = (tuple(truth.completed_subtasks), tuple(truth.fallen_objects), bool(truth.task_success), push)
        if not self.scene_ready or seen == self.twin_seen:
            return None
        self.twin_seen = seen
        if seen[2] != (self.success_since is not None):
            self.success_since = truth.sim_time if seen[2] else None
        return {"completed": list(seen[0]), "fallen": list(seen[1]), "success": seen[2], "sim_time": truth.sim_time,
                "push_time": push}

    def evaluator_end(self, obs: common_pb2.Observation, after_s: float | None) -> str | None:
        """Why the evaluator ends the episode (``SessionConfig.end_after_success_s``) once the twin has shown the
        task done for ``after_s`` seconds of its time; None before that, or when the rule is off."""
        t = sim_time(obs)
        if after_s is None or self.success_since is None or t is None or t - self.success_since < after_s:
            return None
        return f"the evaluator: the twin has shown the task done since {self.success_since:.2f} s"

    def summary(self, status: TaskStatus, link: RobotLink, scheduler: Scheduler, epoch: int,
                ended_at: float | None) -> dict[str, Any]:
        """The content of ``summary.json`` for the task ``status`` on ``link``'s robot."""
        sim = sim_time(link.latest)
        hz = float(link.hello.control_hz) or None
        return {
            "task": status.id, "robot": link.id, "instruction": status.instruction,
            "mode": str(status.mode), "scenario": status.scenario, "seed": status.seed,
            "outcome": status.state, "reason": status.reason, "twin_success": status.twin_success,
            "subtasks": list(self.subtasks),
            "brain_calls": dict(status.brain_calls), "preemptions": dict(status.preemptions),
            "critic_evaluations": self.critic_evaluations, "verdicts_dropped": self.verdicts_dropped,
            "critic_frames_skipped": self.critic_frames_skipped,
            "no_verdicts": scheduler.no_verdicts, "brain_no_plans": self.no_plans,
            "held_ticks": scheduler.held_ticks, "aci_unconfirmed_ticks": scheduler.unconfirmed_ticks,
            "chunks_sent": self.chunks_sent, "actions_sent": self.actions_sent,
            "chunks_discarded": dict(self.chunks_discarded), "final_epoch": epoch,
            "degraded": list(self.degraded),
            "started_at": status.started_at, "ended_at": ended_at,
            "duration_s": (ended_at or time.time()) - (status.started_at or time.time()),
            "sim_time_s": sim, "steps": round(sim * hz) if sim is not None and hz else None, "control_hz": hz,
        }
