"""``trisystem twin``: argument checking, and the commands on the real twin (short episodes)."""

from __future__ import annotations

import json

import av
import pytest

from robot_agent.twin import cli as twin_cli
from trisystem.cli import main


def _error(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["twin", "expert-eval", "--scenario", "kitchen", "--episodes", "1", "--json", "x.json"], "invalid choice"),
    (["twin", "expert-eval", "--scenario", "ordered", "--episodes", "0", "--json", "x.json"],
     "expected a positive integer, got 0"),
    (["twin", "expert-eval", "--scenario", "ordered", "--episodes", "two", "--json", "x.json"],
     "expected a positive integer, got 'two'"),
    (["twin", "expert-eval", "--scenario", "ordered", "--episodes", "1"],
     "the following arguments are required: --json"),
    (["twin", "expert-eval", "--scenario", "ordered", "--episodes", "1", "--seed-start", "-3", "--json", "x"],
     "non-negative integer seed"),
    (["twin", "collect", "--scenario", "all", "--episodes", "1", "--out", "d", "--faults", "1.5"],
     "fault rate in [0, 1], got 1.5"),
    (["twin", "collect", "--scenario", "all", "--episodes", "1"], "required: --out"),
    (["twin", "render", "--scenario", "all", "--seed", "0", "--out", "d"], "invalid choice: 'all'"),
    (["twin", "frobnicate"], "invalid choice: 'frobnicate'"),
    (["twin"], "required: COMMAND"),
])
def test_bad_arguments_give_a_clear_error(capsys, argv, message):
    assert message in _error(capsys, argv)


def test_scenario_choices_match_the_task():
    from robot_agent.twin.task import SCENARIOS

    assert (*SCENARIOS, "all") == twin_cli.SCENARIO_CHOICES
    assert twin_cli.scenarios_of("all") == tuple(SCENARIOS)
    assert twin_cli.scenarios_of("fallen") == ("fallen",)
    with pytest.raises(ValueError, match="unknown scenario"):
        twin_cli.scenarios_of("kitchen")


def test_expert_eval_writes_the_json_table(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["twin", "expert-eval", "--scenario", "ordered", "--episodes", "1", "--seed-start", "3",
                 "--max-steps", "40", "--json", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert list(report) == ["scenarios"] and list(report["scenarios"]) == ["ordered"]
    row = report["scenarios"]["ordered"]
    assert row == {"episodes": 1, "success": 0, "failed_seeds": [3]}  # 40 steps (2 s) cannot finish the task
    printed = capsys.readouterr().out
    assert "ordered" in printed and "rate" in printed


def test_collect_records_a_loadable_dataset(tmp_path):
    from trisystem.dataset.reader import LeRobotDataset

    out = tmp_path / "ds"
    argv = ["twin", "collect", "--scenario", "fallen", "--episodes", "1", "--seed-start", "2", "--max-steps", "20",
            "--faults", "1.0", "--cups-right-only", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    assert main(argv[:-3] + ["--seed-start", "5", "--out", str(out), "--append", "--no-progress"]) == 0
    ds = LeRobotDataset(out)
    assert ds.num_episodes == 2 and ds.info["total_frames"] == 40
    for i, seed in enumerate((2, 5)):
        ep = ds.episode(i)
        assert ep.meta["scenario"] == "fallen" and ep.meta["seed"] == seed and ep.meta["cups_right_only"]
        assert ep.length == 20 and ep.video("cam_high").shape == (20, 224, 224, 3)
        assert ep.meta["segments/start"][0] == 0 and ep.meta["segments/end"][-1] == 20
        assert all(s for s in ep.subtask()) and (ep.subtask_index() >= 0).all()
    with pytest.raises(FileExistsError, match="append=True"):
        main(argv)


def test_render_writes_video_and_contact_sheet(tmp_path, capsys):
    from PIL import Image

    assert main(["twin", "render", "--scenario", "ordered", "--seed", "0", "--out", str(tmp_path),
                 "--max-steps", "12", "--cells", "4"]) == 0
    video, sheet = tmp_path / "ordered_seed0.mp4", tmp_path / "ordered_seed0_sheet.png"
    with av.open(str(video)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 12
    assert Image.open(sheet).size[0] > 4 * 224
    assert str(sheet) in capsys.readouterr().out


def test_relative_paths_go_under_trisystem_home(monkeypatch, tmp_path):
    monkeypatch.setenv("TRISYSTEM_HOME", str(tmp_path))
    assert twin_cli.home_path("data/twin") == tmp_path / "data/twin"
    assert twin_cli.home_path("/abs/x.json") == twin_cli.Path("/abs/x.json")
    monkeypatch.delenv("TRISYSTEM_HOME")
    assert twin_cli.home_path("data/twin") == twin_cli.Path("data/twin")


def test_collect_resumes_and_records_each_attempts_arm(tmp_path):
    """A second run with --resume records only the missing (scenario, seed) pairs; every attempt names its arm and
    its arm-explicit phrasing."""
    from trisystem import vocabulary
    from trisystem.dataset.reader import LeRobotDataset

    out = tmp_path / "ds"
    base = ["twin", "collect", "--scenario", "ordered", "--max-steps", "15", "--out", str(out), "--no-progress"]
    assert main(base + ["--episodes", "2", "--batch", "1"]) == 0
    assert main(base + ["--episodes", "3", "--resume"]) == 0
    ds = LeRobotDataset(out)
    assert [m["seed"] for m in ds.episodes] == [0, 1, 2]
    vocab = vocabulary.load()
    for m in ds.episodes:
        for arm, explicit, text in zip(m["segments/arm"], m["segments/subtask_explicit"], m["segments/subtask"],
                                       strict=True):
            assert vocab.get(explicit).arm == arm and vocab.base_of(explicit).text == vocab.base_of(text).text
