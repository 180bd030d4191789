"""Closed-loop scoring from the twin's trace records, and one real episode through ``trisystem eval episodes``."""

from __future__ import annotations

import json
from pathlib import Path

from trisystem import cli, vocabulary
from trisystem.evaluation.closed_loop import score, table
from trisystem.intervals import wilson

VOCAB = vocabulary.load()
G = [s.text for s in VOCAB.subtasks]


def _run(tmp_path: Path, records: list[dict], scenario: str = "fallen") -> Path:
    (tmp_path / "trace.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    return tmp_path


def test_scores_the_subtasks_the_twin_saw_done(tmp_path: Path) -> None:
    def twin(t: float, completed: list[str], fallen: list[str]) -> dict:
        return {"type": "twin", "completed": completed, "fallen": fallen, "success": False, "sim_time": t}

    trace = [{"type": "brain", "subtask": G[0]}, twin(0.1, [], []), twin(9.0, [G[0]], []),
             {"type": "brain", "subtask": G[1]}, twin(12.0, [G[0]], ["cup_a"]),
             {"type": "brain", "subtask": G[3]}, twin(20.0, [G[0]], [])]
    summary = {"scenario": "fallen", "seed": 3, "mode": "tri", "outcome": "timeout", "brain_calls": {"start": 1}}
    o = score(_run(tmp_path, trace), summary)
    assert o.required == G[:3] + [G[3]] and o.attempted == [G[0], G[1], G[3]]
    assert o.completed == [G[0], G[3]] and not o.success
    t = table([o])["fallen"]
    assert t["subtask_success"] == 2 / 3 and t["per_subtask"][G[1]]["rate"] == 0.0
    assert t["per_subtask"][G[2]]["attempted"] == 0 and t["per_subtask"][G[2]]["rate"] is None
    m = o.measures  # the switch to the cup's subtask is explained by the fall, the first by the large bowl's goal
    assert m["ended"] == "time limit" and not m["false_completion"] and m["oscillations"] == 0 == m["idle_plans"]
    assert m["brain_call_minimum"] == 1 + 4 + 1 and m["flush_after_push_ticks"] is None and m["held_empty_s"] is None


def test_wilson_interval() -> None:
    lo, hi = wilson(16, 20)
    assert 0.58 < lo < 0.59 and 0.91 < hi < 0.93
    assert wilson(0, 0) == (0.0, 1.0) and wilson(20, 20)[1] == 1.0


def test_one_episode_through_the_stack(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    assert cli.main(["eval", "episodes", "--cerebellum", "scripted", "--critic", "oracle", "--scenario", "ordered",
                     "--episodes", "1", "--time-limit", "8", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["backends"] == {"brain": "oracle", "cerebellum": "scripted", "critic": "oracle"}
    ep = doc["episodes"][0]
    assert ep["scenario"] == "ordered" and ep["seed"] == 2000 and ep["brain_calls"]["start"] == 1
    assert ep["attempted"] and doc["table"]["ordered"]["episodes"] == 1
