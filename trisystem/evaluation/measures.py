"""What one episode's run folder says besides success, read as the evaluator reads it (the trace's ``twin`` records
are the twin's truth, which no model sees), and what two runs of one episode on the simulated clock must agree on.

Per episode (``measures``):

- how it ended: ``claimed`` (the Brain named the terminal subtask), ``evaluator`` (the twin had shown the task done
  for the set time), ``time limit``, or the orchestrator's outcome (``failed``, ``stopped``); a claim the twin does
  not back at the end is a false completion;
- Brain calls by reason, and against the fewest the episode needs (``triggers.audit``);
- anomaly onset to flush, in ticks: from the first frame that shows the push begun to the ``<aci>`` preemption's
  flush (Fallen; None when nothing flushed, as in the modes without a Critic);
- stagnation resets; oscillations: subtask switches that neither a completion (the twin shows the previous subtask's
  goal met, or the task done before the terminal answer) nor an accident (a cup lies fallen when the recovery subtask
  is named) explains;
- idle plans: Brain answers that leave the robot nothing to do, a subtask whose goal the twin already shows met or
  righting a cup while none lies fallen (after a reset the same frame and memory ask again, so one such answer
  tends to repeat until the time limit);
- time holding with an empty buffer (simulated clock only: the lockstep session counts those ticks).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trisystem import vocabulary
from trisystem.evaluation.triggers import audit, goal_holds, push_record

EVALUATOR = "the evaluator"  # how the orchestrator's reason for an evaluator's end begins (orchestrator.tally)


def read_trace(run_dir: Path) -> list[dict[str, Any]]:
    """The records of ``run_dir/trace.jsonl``."""
    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines() if line.strip()]


def ended_by(summary: dict[str, Any]) -> str:
    """How the episode ended (module doc)."""
    outcome = summary["outcome"]
    if outcome == "succeeded":
        return "claimed"
    if outcome == "timeout":
        return "time limit"
    if outcome == "stopped" and str(summary.get("reason", "")).startswith(EVALUATOR):
        return "evaluator"
    return str(outcome)


def flush_after_push(trace: list[dict[str, Any]], hz: float) -> int | None:
    """Ticks from the first frame showing the push begun to the ``<aci>`` flush after it; None without both."""
    push = push_record(trace)
    if push is None:
        return None
    flush = next((r for r in trace if r["type"] == "trigger" and r["trigger"] == "anomaly"
                  and r.get("sim_time") is not None and r["sim_time"] >= push["sim_time"]), None)
    if flush is None:
        return None
    if "tick" in push and "tick" in flush:
        return int(flush["tick"] - push["tick"])
    return round((flush["sim_time"] - push["sim_time"]) * hz)


def oscillations(trace: list[dict[str, Any]]) -> int:
    """Subtask switches of the Brain that no completion or accident explains (module doc)."""
    v = vocabulary.load()
    twin: dict[str, Any] = {"completed": [], "fallen": [], "success": False}
    previous: str | None = None
    count = 0
    for r in trace:
        if r["type"] == "twin":
            twin = r
        elif r["type"] == "brain" and r.get("subtask"):
            new = r["subtask"]
            if previous is not None and new != previous:
                if new == v.terminal:
                    explained = bool(twin["success"])
                elif v.base_of(new).recovery and twin["fallen"]:
                    explained = True
                else:
                    explained = goal_holds(twin, previous)
                count += not explained
            previous = new
    return count


def idle_plans(trace: list[dict[str, Any]]) -> int:
    """Brain answers naming a subtask with nothing to do (module doc); the terminal answer is the claim's measure."""
    v = vocabulary.load()
    twin: dict[str, Any] = {"completed": [], "fallen": []}
    count = 0
    for r in trace:
        if r["type"] == "twin":
            twin = r
        elif r["type"] == "brain" and r.get("subtask") and r["subtask"] != v.terminal:
            count += goal_holds(twin, r["subtask"])
    return count


def measures(run_dir: Path, summary: dict[str, Any], required: list[str], success: bool) -> dict[str, Any]:
    """The per-episode figures of the module doc for the episode in ``run_dir``."""
    trace = read_trace(run_dir)
    hz = float(summary.get("control_hz") or 20.0)
    calls = dict(summary.get("brain_calls") or {})
    minimum = audit(run_dir, required)["brain_call_minimum"]
    held = summary.get("held_empty_ticks")
    ended = ended_by(summary)
    return {
        "ended": ended, "false_completion": ended == "claimed" and not success,
        "clock": summary.get("clock", "wall"), "ticks": summary.get("ticks"), "sim_time_s": summary.get("sim_time_s"),
        "brain_calls": calls, "brain_calls_total": sum(calls.values()), "brain_call_minimum": minimum,
        "flush_after_push_ticks": flush_after_push(trace, hz),
        "stagnation_resets": int((summary.get("preemptions") or {}).get("stagnation", 0)),
        "oscillations": oscillations(trace), "idle_plans": idle_plans(trace),
        "held_empty_s": None if held is None else held / hz, "wall_s": summary.get("duration_s"),
    }


# What two runs of one episode on the simulated clock must agree on, per record type: every field but the wall
# clock's (``t``, latencies, model seconds, wall stamps) and the agent's observation numbers (``seq``, which count
# across episodes); epochs counted from the episode's first (``clock`` record).
_COMPARED = {
    "brain": ("reason", "memory", "subtask"),
    "trigger": ("trigger", "memory", "reset", "subtask", "epoch"),
    "flush": ("epoch", "why"),
    "chunk": ("epoch", "subtask", "executed", "reason", "actions"),
    "verdict": ("kind", "bin", "text", "epoch", "subtask", "dropped"),
    "twin": ("completed", "fallen", "success", "sim_time", "push_time"),
    "reset": ("epoch",), "reset_done": ("epoch", "ok"),
    "episode_end": ("outcome", "twin_success"),
}


def lockstep_trace(trace: list[dict[str, Any]]) -> list[tuple[Any, ...]]:
    """The records of a simulated-clock trace that must repeat exactly: (tick, type, compared fields...)."""
    clock = next((r for r in trace if r["type"] == "clock"), None)
    if clock is None:
        raise ValueError("not a simulated-clock trace: it has no clock record")
    first = int(clock["first_epoch"])
    out = []
    for r in trace:
        fields = _COMPARED.get(r["type"])
        if fields is None:
            continue
        values = [r.get(f) - first if f == "epoch" and r.get(f) is not None else r.get(f) for f in fields]
        if r["type"] == "twin":
            values = [round(x, 6) if isinstance(x, float) else x for x in values]
        out.append((r["tick"], r["type"], *(json.dumps(x) if isinstance(x, list) else x for x in values)))
    return out
