"""Closed-loop episodes through the real stack, scored from the twin's own account.

Each episode runs as a task through the REST API; the orchestrator's trace records the twin's truth whenever it
changes (``twin`` records: goals met, objects fallen, task success). From them the evaluator scores what the
episode achieved: the task, and each subtask it needed (the three pick-and-place goals, and righting the cup when a
cup fell). Per-subtask success counts the subtasks that were attempted (named by the Brain, or met): a subtask the
episode never reached because an earlier one failed is not counted against the policy. Rates come with Wilson 95 %
intervals.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from trisystem import vocabulary
from trisystem.intervals import wilson
from trisystem.launcher import Stack, StackConfig, control_token, robot_connected
from trisystem.run import start_task, wait_task


@dataclass
class EpisodeOutcome:
    """What one episode achieved in the twin, and what it cost."""

    scenario: str
    seed: int
    mode: str
    state: str
    success: bool
    required: list[str]
    attempted: list[str]
    completed: list[str]
    brain_calls: dict[str, int] = field(default_factory=dict)
    sim_time_s: float | None = None
    run_dir: str = ""


def score(run_dir: Path, summary: dict[str, Any]) -> EpisodeOutcome:
    """Score an episode from its run folder: the twin records of ``trace.jsonl`` and ``summary.json``."""
    vocab = vocabulary.load()
    goals = [s.text for s in vocab.subtasks if not s.recovery]
    recovery = next(s.text for s in vocab.subtasks if s.recovery)
    trace = [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]
    twin = [r for r in trace if r["type"] == "twin"]
    named = {vocab.base_of(r["subtask"]).text for r in trace if r["type"] == "brain" and r.get("subtask")
             and r["subtask"] != vocab.terminal and r["subtask"] != vocab.instruction}
    fell = any(r["fallen"] for r in twin)
    last = twin[-1] if twin else {"completed": [], "fallen": [], "success": False}
    required = goals + ([recovery] if fell else [])
    completed = [g for g in goals if g in last["completed"]] + ([recovery] if fell and not last["fallen"] else [])
    attempted = [g for g in required if g in named or g in completed]
    return EpisodeOutcome(scenario=summary["scenario"], seed=int(summary["seed"]), mode=summary["mode"],
                          state=summary["outcome"], success=bool(last["success"]), required=required,
                          attempted=attempted, completed=completed, brain_calls=dict(summary.get("brain_calls") or {}),
                          sim_time_s=summary.get("sim_time_s"), run_dir=str(run_dir))


def table(outcomes: Sequence[EpisodeOutcome]) -> dict[str, Any]:
    """Per scenario: episodes succeeded with their interval, per-subtask success (completed of required, pooled
    and per subtask), Brain calls per episode."""
    out: dict[str, Any] = {}
    for sc in dict.fromkeys(o.scenario for o in outcomes):
        eps = [o for o in outcomes if o.scenario == sc]
        k = sum(o.success for o in eps)
        req = sum(len(o.attempted) for o in eps)
        done = sum(len(o.completed) for o in eps)
        per: dict[str, Any] = {}
        for o in eps:
            for g in o.required:
                row = per.setdefault(g, {"completed": 0, "attempted": 0, "required": 0})
                row["required"] += 1
                row["attempted"] += g in o.attempted
                row["completed"] += g in o.completed
        for row in per.values():
            row["rate"] = row["completed"] / row["attempted"] if row["attempted"] else None
            row["ci95"] = wilson(row["completed"], row["attempted"])
        out[sc] = {"episodes": len(eps), "successes": k, "success_rate": k / len(eps),
                   "success_ci95": wilson(k, len(eps)), "subtask_success": done / req if req else None,
                   "subtask_ci95": wilson(done, req), "per_subtask": per,
                   "brain_calls_per_episode": sum(sum(o.brain_calls.values()) for o in eps) / len(eps)}
    return out


def run(config: StackConfig, scenarios: Sequence[str], seeds: Sequence[int], mode: str = "tri",
        time_limit_s: float = 120.0, progress: bool = True) -> list[EpisodeOutcome]:
    """Start the stack of ``config``, run every (scenario, seed) episode in ``mode``, stop the stack."""
    token = control_token(config.home)
    stack = Stack(config, token)
    outcomes = []
    try:
        stack.start()
        stack.wait_ready()
        deadline = time.monotonic() + 60
        while not robot_connected(config):
            if time.monotonic() > deadline:
                raise RuntimeError("the twin agent did not connect")
            time.sleep(0.2)
        plan = [(sc, s) for sc in scenarios for s in seeds]
        for sc, seed in tqdm(plan, desc=f"{mode} episodes", unit="ep", disable=not progress):
            task = start_task(config, token, scenario=sc, mode=mode, seed=seed, time_limit_s=time_limit_s)
            status = wait_task(config, task, timeout_s=time_limit_s + 120)
            run_dir = Path(status["run_dir"])
            summary_path = run_dir / "summary.json"
            t0 = time.monotonic()
            while not summary_path.exists() and time.monotonic() - t0 < 30:
                time.sleep(0.2)
            outcomes.append(score(run_dir, json.loads(summary_path.read_text())))
    finally:
        stack.stop()
    return outcomes


def report(outcomes: Sequence[EpisodeOutcome], extra: dict[str, Any]) -> dict[str, Any]:
    """The JSON document of an evaluation: its settings, the per-scenario table and every episode."""
    return {**extra, "table": table(outcomes), "episodes": [asdict(o) for o in outcomes]}
