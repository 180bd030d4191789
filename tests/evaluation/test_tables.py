"""``trisystem eval table1`` on the oracle backends (one scenario, one short trial per mode), episodes of two twin
agents side by side on one stack, resumed from their run folders, and the backends of ``eval table2``'s cases."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trisystem import cli
from trisystem.evaluation.tables import PAPER_TABLE1


def test_table1_one_trial_per_mode_on_oracle_backends(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRISYSTEM_HOME", str(tmp_path))
    out = tmp_path / "results"
    assert cli.main(["eval", "table1", "--backends", "oracle", "--scenario", "ordered", "--trials", "1",
                     "--time-limit", "2", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "table1.json").read_text())
    assert list(doc["cells"]) == ["single", "dual", "tri"] and doc["clock"] == "sim" and doc["charge"] == "zero"
    assert doc["seeds"] == [2000] and doc["notes"] == []
    calls = {mode: doc["cells"][mode]["ordered"]["brain_calls_by_reason"] for mode in doc["cells"]}
    assert calls["single"] == {} and calls["tri"] == {"start": 1.0} and calls["dual"]["chunk"] >= 1
    for cell in (doc["cells"][m]["ordered"] for m in doc["cells"]):
        assert cell["episodes"] == 1 and cell["successes"] == 0 and cell["ended"] == {"time limit": 1}
        assert cell["sim_time_s_mean"] == pytest.approx(2.0) and cell["held_empty_s_per_episode"] == 0.0
    md = (out / "table1.md").read_text()
    assert f"| Tri (paper) | {PAPER_TABLE1['tri']['ordered']}/10 |" in md and "| Tri (ours) | 0/1 (0 %, 0–79) |" in md
    assert (out / "table1.png").stat().st_size > 10_000
    kept = tmp_path / "runs" / "table1-oracle" / "tri" / "ordered-2000"
    assert (kept / "outcome.json").exists() and (kept / "trace.jsonl").exists()


def test_two_robots_share_one_stack_and_a_rerun_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRISYSTEM_HOME", str(tmp_path))
    runs, report = tmp_path / "episodes", tmp_path / "eval.json"
    args = ["eval", "episodes", "--cerebellum", "scripted", "--critic", "oracle", "--scenario", "ordered",
            "--episodes", "2", "--time-limit", "2", "--robots", "2", "--runs", str(runs), "--json", str(report),
            "--quiet"]
    assert cli.main(args) == 0
    doc = json.loads(report.read_text())
    robots = {json.loads((Path(e["run_dir"]) / "summary.json").read_text())["robot"] for e in doc["episodes"]}
    assert robots == {"eval-0", "eval-1"} and doc["robots"] == 2
    assert [e["seed"] for e in doc["episodes"]] == [2000, 2001]
    assert all(e["measures"]["ticks"] == 40 and e["brain_calls"] == {"start": 1} for e in doc["episodes"])
    # an outcome written before a measure existed: the resumed report scores it again from the trace
    older = runs / "ordered-2000" / "outcome.json"
    stale = json.loads(older.read_text())
    del stale["measures"]["idle_plans"]
    older.write_text(json.dumps(stale))
    stamps = {p: p.stat().st_mtime_ns for p in runs.glob("*/outcome.json")}
    assert len(stamps) == 2
    assert cli.main([*args[:args.index("--robots")], "--robots", "1", *args[args.index("--runs"):]]) == 0
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/outcome.json")} == stamps  # nothing ran again
    assert json.loads(report.read_text())["episodes"] == doc["episodes"]


def test_table2_cases_name_their_backends_and_what_runs_in_place_of_a_missing_checkpoint(tmp_path: Path) -> None:
    import argparse

    from trisystem.evaluation.table2 import CASES, case_backends

    given = tmp_path / "flow-arm"
    given.mkdir()
    args = argparse.Namespace(backends="learned", flow=str(tmp_path / "none"), flow_no_left_bowls=str(tmp_path / "no"),
                              flow_arm_explicit=str(given), brain=str(tmp_path / "b"),
                              brain_arm_explicit=str(tmp_path / "ba"))
    chosen = {case: case_backends(case, args) for case in CASES}
    assert chosen["case4"][0]["brain"] == ("oracle", ("arm_explicit=true",))
    assert chosen["case3"][0]["cerebellum"] == ("flow", (f"checkpoint={given}",))
    assert chosen["case1"][0]["cerebellum"] == ("scripted", ()) and any("no flow checkpoint" in n
                                                                          for n in chosen["case1"][1])
    assert chosen["case3"][0]["brain"] == ("oracle", ("arm_explicit=true",))  # no learned arm-explicit Brain here
    assert any("no learned Brain" in n for n in chosen["case3"][1])
    assert not any("Brain" in n for n in chosen["case4"][1])  # case 4's Brain is the ground truth by design
    args.backends = "oracle"
    assert case_backends("case2", args) == ({"brain": ("oracle", ()), "cerebellum": ("scripted", ()),
                                             "critic": ("oracle", ())}, [])


@pytest.mark.slow
def test_single_mode_ends_once_the_twin_shows_the_task_done(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The Single baseline names no terminal subtask: the evaluator's end rule ends its episode, not the limit."""
    monkeypatch.setenv("TRISYSTEM_HOME", str(tmp_path))
    out = tmp_path / "results"
    assert cli.main(["eval", "table1", "--backends", "oracle", "--modes", "single", "--scenario", "fallen",
                     "--trials", "1", "--out", str(out), "--quiet"]) == 0
    cell = json.loads((out / "table1.json").read_text())["cells"]["single"]["fallen"]
    assert cell["successes"] == 1 and cell["ended"] == {"evaluator": 1} and cell["sim_time_s_mean"] < 150
