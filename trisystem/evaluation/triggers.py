"""The Critic's triggers audited against the twin's account in a run's trace.

A completion trigger is false when the twin does not show that subtask's goal met at the trigger (for righting the
cup: when a cup still lies fallen). An ``<aci>`` trigger is true when a cup fell within ``ACCIDENT_WINDOW`` of it
(the push is seen a few ticks before the cup passes 60° of tilt, the twin's "fallen"); any other is false. The
fewest Brain calls an episode needs are one to start, one per subtask it needed, one per accident.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trisystem import vocabulary

BRAIN_CALL_BUDGET = 1.5  # the goal: Brain calls within 1.5x the episode's minimum
ACCIDENT_WINDOW = (-1.0, 3.0)  # seconds of sim time from a cup's fall: an <aci> inside it answers that accident


def goal_holds(twin: dict[str, Any], subtask: str) -> bool:
    """Whether a twin record shows ``subtask``'s goal met: righting the cup holds while no cup lies fallen."""
    base = vocabulary.load().base_of(subtask)
    return not twin["fallen"] if base.recovery else base.text in twin["completed"]


def audit(run_dir: Path, required: list[str]) -> dict[str, Any]:
    """Every trigger of a run marked true or false, the falls, the Critic's V_t timeline and the Brain-call
    minimum of the episode."""
    trace = [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]
    twin = [r for r in trace if r["type"] == "twin"]
    falls = [b["sim_time"] for a, b in zip([{"fallen": []}, *twin], twin, strict=False) if b["fallen"] and
             not a["fallen"]]
    marked = []
    for r in (r for r in trace if r["type"] == "trigger"):
        t = r.get("sim_time")
        state = next((w for w in reversed(twin) if t is not None and w["sim_time"] <= t), None)
        if r["trigger"] == "completed":
            false = state is None or not goal_holds(state, r["subtask"])
        elif r["trigger"] == "anomaly":
            false = not any(ACCIDENT_WINDOW[0] <= (t or 0.0) - f <= ACCIDENT_WINDOW[1] for f in falls)
        else:
            false = False  # stagnation is the scheduler's own clock, not a Critic claim
        marked.append({"trigger": r["trigger"], "subtask": r.get("subtask"), "sim_time": t, "false": false})
    values = [(r["sim_time"], r["value"]) for r in trace if r["type"] == "verdict" and r.get("value") is not None
              and r.get("sim_time") is not None]
    push = push_record(trace)
    return {"triggers": marked, "falls": falls, "values": values,
            "push_time": None if push is None else push["sim_time"],
            "false_completions": sum(m["false"] for m in marked if m["trigger"] == "completed"),
            "false_aci": sum(m["false"] for m in marked if m["trigger"] == "anomaly"),
            "brain_call_minimum": 1 + len(required) + len(falls)}


def push_record(trace: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The first ``twin`` record that shows the push begun (Fallen), or None."""
    return next((r for r in trace if r["type"] == "twin" and r.get("push_time") is not None), None)


def within_budget(brain_calls: int, minimum: int) -> bool:
    """Whether an episode's Brain calls are within ``BRAIN_CALL_BUDGET`` times the fewest it needs."""
    return brain_calls <= BRAIN_CALL_BUDGET * minimum


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """One V_t timeline per episode, each trigger marked (false ones red), Brain calls against the minimum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(11, 1.6 * len(rows) + 0.6), squeeze=False)
    colors = {"completed": "tab:green", "anomaly": "tab:orange", "stagnation": "tab:purple"}
    for ax, row in zip(axes[:, 0], rows, strict=True):
        a = row["audit"]
        if a["values"]:
            t, val = zip(*a["values"], strict=True)
            ax.plot(t, val, ".", ms=1.5, color="tab:blue")
        for m in a["triggers"]:
            if m["sim_time"] is not None:
                ax.axvline(m["sim_time"], color="red" if m["false"] else colors.get(m["trigger"], "k"), lw=1.2)
        for f in a["falls"]:
            ax.axvline(f, color="k", ls=":", lw=1)
        ax.set_ylim(-1.05, 0.05)
        ax.set_title(f"{row['scenario']} {row['seed']}: Brain calls {row['brain_calls']} (minimum "
                     f"{a['brain_call_minimum']}), false completions {a['false_completions']}, false <aci> "
                     f"{a['false_aci']}", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[-1, 0].set_xlabel("sim time (s): green completion, orange <aci>, red false, dotted a cup's fall")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
