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
    trace = [{"type": "brain", "subtask": G[0]}, {"type": "twin", "completed": [], "fallen": [], "success": False},
             {"type": "twin", "completed": [G[0]], "fallen": [], "success": False},
             {"type": "brain", "subtask": G[1]}, {"type": "twin", "completed": [G[0]], "fallen": ["cup_a"],
                                                  "success": False},
             {"type": "brain", "subtask": G[3]}, {"type": "twin", "completed": [G[0]], "fallen": [],
                                                  "success": False}]
    summary = {"scenario": "fallen", "seed": 3, "mode": "tri", "outcome": "timeout", "brain_calls": {"start": 1}}
    o = score(_run(tmp_path, trace), summary)
    assert o.required == G[:3] + [G[3]] and o.attempted == [G[0], G[1], G[3]]
    assert o.completed == [G[0], G[3]] and not o.success
    t = table([o])["fallen"]
    assert t["subtask_success"] == 2 / 3 and t["per_subtask"][G[1]]["rate"] == 0.0
    assert t["per_subtask"][G[2]]["attempted"] == 0 and t["per_subtask"][G[2]]["rate"] is None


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
