"""Closed-loop episodes through the real stack, scored from the twin's own account.

Each episode runs as a task through the REST API; the orchestrator's trace records the twin's truth whenever it
changes (``twin`` records: goals met, objects fallen, task success). From them the evaluator scores what the
episode achieved: the task, and each subtask it needed (the three pick-and-place goals, and righting the cup when a
cup fell). Per-subtask success counts the subtasks that were attempted (named by the Brain, or met): a subtask the
episode never reached because an earlier one failed is not counted against the policy. Rates come with Wilson 95 %
intervals; the other figures of an episode are ``measures``'.

Several robots of one stack run episodes side by side (one worker thread each). With an episodes folder, every
finished episode's run folder moves to ``<folder>/<scenario>-<seed>/`` with its scored ``outcome.json`` written last,
so an interrupted evaluation resumes with the episodes that have none; the kept ones are scored again from their
traces.
"""

from __future__ import annotations

import json
import queue
import shutil
import statistics
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from trisystem import vocabulary
from trisystem.evaluation.measures import measures
from trisystem.evaluation.triggers import within_budget
from trisystem.intervals import wilson
from trisystem.launcher import Stack, StackConfig, control_token, robot_connected
from trisystem.run import start_task, wait_task

OUTCOME = "outcome.json"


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
    measures: dict[str, Any] = field(default_factory=dict)  # ``trisystem.evaluation.measures``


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
    success = bool(last["success"])
    return EpisodeOutcome(scenario=summary["scenario"], seed=int(summary["seed"]), mode=summary["mode"],
                          state=summary["outcome"], success=success, required=required,
                          attempted=attempted, completed=completed, brain_calls=dict(summary.get("brain_calls") or {}),
                          sim_time_s=summary.get("sim_time_s"), run_dir=str(run_dir),
                          measures=measures(run_dir, summary, required, success))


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
                   "brain_calls_per_episode": sum(sum(o.brain_calls.values()) for o in eps) / len(eps),
                   **_figures([o.measures for o in eps])}
    return out


def _mean(values: list[Any]) -> float | None:
    """The mean, or None when a value is missing (a figure the clock does not give) or there are none."""
    return None if not values or any(v is None for v in values) else sum(values) / len(values)


def _figures(ms: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's means (and medians) of the per-episode measures."""
    if not ms or any(not m for m in ms):
        return {}
    reasons = sorted({r for m in ms for r in m["brain_calls"]})
    flushes = [m["flush_after_push_ticks"] for m in ms if m["flush_after_push_ticks"] is not None]
    ended: dict[str, int] = {}
    for m in ms:
        ended[m["ended"]] = ended.get(m["ended"], 0) + 1
    within = sum(within_budget(m["brain_calls_total"], m["brain_call_minimum"]) for m in ms)
    return {"brain_calls_by_reason": {r: _mean([m["brain_calls"].get(r, 0) for m in ms]) for r in reasons},
            "brain_calls_within_1.5x_minimum": within, "brain_calls_within_1.5x_minimum_ci95": wilson(within, len(ms)),
            "sim_time_s_mean": _mean([m["sim_time_s"] for m in ms]),
            "flush_after_push_ticks_median": statistics.median(flushes) if flushes else None,
            "flush_after_push_ticks": flushes,
            "stagnation_resets_per_episode": _mean([m["stagnation_resets"] for m in ms]),
            "oscillations_per_episode": _mean([m["oscillations"] for m in ms]),
            "idle_plans_per_episode": _mean([m["idle_plans"] for m in ms]),
            "held_empty_s_per_episode": _mean([m["held_empty_s"] for m in ms]),
            "false_completions": sum(m["false_completion"] for m in ms), "ended": ended}


def run(config: StackConfig, scenarios: Sequence[str], seeds: Sequence[int], mode: str = "tri",
        time_limit_s: float = 120.0, progress: bool = True, episodes_dir: Path | None = None,
        wall_timeout_s: float | None = None, stack: Stack | None = None) -> list[EpisodeOutcome]:
    """Run every (scenario, seed) episode in ``mode`` on the robots of ``config``: on ``stack`` when given (it runs
    ``config``), else on a stack started and stopped here.

    ``episodes_dir``: keep each finished episode there and skip those already kept (module doc). A robot waits up
    to ``wall_timeout_s`` wall seconds for one episode (None: as long as it takes; the session ends itself).
    """
    plan = [(sc, s) for sc in scenarios for s in seeds]
    kept: dict[tuple[str, int], EpisodeOutcome] = {}
    if episodes_dir is not None:
        for sc, s in plan:
            folder = episodes_dir / f"{sc}-{s}"
            if (folder / OUTCOME).exists():
                # scored again from its trace: a measure added since the episode ran covers it too
                kept[(sc, s)] = score(folder, json.loads((folder / "summary.json").read_text()))
    todo: queue.SimpleQueue[tuple[str, int]] = queue.SimpleQueue()
    for item in plan:
        if item not in kept:
            todo.put(item)
    if todo.empty():
        return [kept[p] for p in plan]
    own = stack is None
    running = Stack(config, control_token(config.home)) if stack is None else stack
    token = running.token
    lock = threading.Lock()
    errors: list[BaseException] = []
    bar = tqdm(total=len(plan), initial=len(kept), desc=f"{mode} episodes", unit="ep", disable=not progress)

    def worker(robot: str) -> None:
        while not errors:
            try:
                sc, seed = todo.get_nowait()
            except queue.Empty:
                return
            try:
                outcome = _episode(config, token, robot, sc, seed, mode, time_limit_s, wall_timeout_s, episodes_dir)
            except BaseException as e:  # the first failure stops every worker; run() re-raises it
                errors.append(e)
                return
            with lock:
                kept[(sc, seed)] = outcome
                bar.update()

    try:
        if own:
            running.start()
            running.wait_ready()
        threads = [threading.Thread(target=worker, args=(r,), name=f"eval {r}") for r in config.robot_ids()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        bar.close()
        if own:
            running.stop()
    if errors:
        raise errors[0]
    return [kept[p] for p in plan]


def _episode(config: StackConfig, token: str, robot: str, scenario: str, seed: int, mode: str, time_limit_s: float,
             wall_timeout_s: float | None, episodes_dir: Path | None) -> EpisodeOutcome:
    """One episode on ``robot``, scored (and kept in ``episodes_dir`` when given)."""
    deadline = time.monotonic() + 60
    while not robot_connected(config, robot):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the twin agent {robot} is not connected")
        time.sleep(0.2)
    task = start_task(config, token, scenario=scenario, mode=mode, seed=seed, time_limit_s=time_limit_s, robot=robot)
    status = wait_task(config, task, timeout_s=wall_timeout_s)
    run_dir = Path(status["run_dir"])
    summary_path = run_dir / "summary.json"
    t0 = time.monotonic()
    while not summary_path.exists() and time.monotonic() - t0 < 30:
        time.sleep(0.2)
    if episodes_dir is not None:
        kept = episodes_dir / f"{scenario}-{seed}"
        if kept.exists():  # an interrupted attempt's folder: this run replaces it
            shutil.rmtree(kept)
        kept.parent.mkdir(parents=True, exist_ok=True)
        run_dir = Path(shutil.move(run_dir, kept))
    outcome = score(run_dir, json.loads((run_dir / "summary.json").read_text()))
    if episodes_dir is not None:
        (run_dir / OUTCOME).write_text(json.dumps(asdict(outcome), indent=2) + "\n")
    return outcome


def report(outcomes: Sequence[EpisodeOutcome], extra: dict[str, Any]) -> dict[str, Any]:
    """The JSON document of an evaluation: its settings, the per-scenario table and every episode."""
    return {**extra, "table": table(outcomes), "episodes": [asdict(o) for o in outcomes]}
