"""Triggers audited against the twin's account, and ``trisystem critic closed-loop`` on one short episode."""

from __future__ import annotations

import json
from pathlib import Path

from trisystem import cli, vocabulary
from trisystem.evaluation.critic import critic_figures
from trisystem.evaluation.triggers import audit

VOCAB = vocabulary.load()
G = [s.text for s in VOCAB.subtasks]


def test_false_completions_and_false_aci_are_told_from_the_twin(tmp_path: Path) -> None:
    trace = [
        {"type": "twin", "completed": [], "fallen": [], "success": False, "sim_time": 0.0},
        {"type": "trigger", "trigger": "completed", "subtask": G[0], "sim_time": 2.0},  # not done yet: false
        {"type": "twin", "completed": [G[0]], "fallen": [], "success": False, "sim_time": 3.0},
        {"type": "trigger", "trigger": "completed", "subtask": G[0], "sim_time": 3.1},  # done: true
        {"type": "trigger", "trigger": "anomaly", "subtask": G[1], "sim_time": 4.0},  # nothing fell: false
        {"type": "twin", "completed": [G[0]], "fallen": ["cup_a"], "success": False, "sim_time": 6.0},
        {"type": "trigger", "trigger": "anomaly", "subtask": G[1], "sim_time": 5.6},  # the push, seen early: true
        {"type": "verdict", "value": -0.5, "sim_time": 1.0},
    ]
    (tmp_path / "trace.jsonl").write_text("\n".join(json.dumps(r) for r in trace) + "\n")
    a = audit(tmp_path, G[:3] + [G[3]])
    assert [m["false"] for m in a["triggers"]] == [True, False, True, False]
    assert (a["false_completions"], a["false_aci"], a["falls"]) == (1, 1, [6.0])
    assert a["brain_call_minimum"] == 1 + 4 + 1 and a["values"] == [(1.0, -0.5)]
    assert a["push_time"] is None  # no push recorded


def _row(false_completions: int, calls: int, push: float | None, flush: int | None) -> dict:
    return {"scenario": "fallen", "success": True, "brain_calls": calls, "flush_after_push_ticks": flush,
            "audit": {"false_completions": false_completions, "false_aci": 0, "brain_call_minimum": 6,
                      "push_time": push}}


def test_closed_loop_goals_are_counted_per_episode_with_intervals() -> None:
    rows = [_row(0, 6, 3.0, 2), _row(2, 10, 3.0, 5), _row(0, 9, 3.0, None), _row(0, 7, None, None)]
    f = critic_figures(rows)
    assert f["false_completions_per_episode"] == 0.5 and f["false_completions_per_episode_ci95"][0] == 0.0
    assert f["brain_calls_within_1.5x_minimum"] == 3 and f["brain_calls"] == 32 and f["brain_call_minimum"] == 24
    assert (f["push_caught_within_3_ticks"], f["pushes"]) == (1, 3)  # 5 ticks is late, no flush is a miss
    assert f["episodes_without_a_false_trigger"] == 3


def test_closed_loop_writes_the_audit_and_the_timelines(tmp_path: Path) -> None:
    out = tmp_path / "closed.json"
    assert cli.main(["critic", "closed-loop", "--scenario", "ordered", "--episodes", "1", "--time-limit", "4",
                     "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["backends"] == {"brain": "oracle", "cerebellum": "scripted", "critic": "florence2"}
    row = doc["critic"]["per_episode"][0]
    assert row["brain_call_minimum"] == 4 and row["brain_calls"] >= 1
    assert "false_completions_per_episode" in doc["critic"] and (tmp_path / "closed.png").stat().st_size > 1000
