"""``trisystem cerebellum probe``: a backend on the real twin in one process, the twin's truth naming the subtask."""

from __future__ import annotations

import json
from pathlib import Path

from trisystem import cli


def test_the_scripted_expert_probed_finishes_ordered_and_its_grasps_are_on_their_objects(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    assert cli.main(["cerebellum", "probe", "--backend", "scripted", "--seed-start", "0", "--episodes", "1",
                     "--ticks", "900", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    ep = doc["episodes"][0]
    assert doc["summary"]["success"] == 1 and set(ep["goals"]) == {"large bowl", "small bowl", "cup"}
    assert ep["goals"]["large bowl"] < ep["goals"]["small bowl"] < ep["goals"]["cup"] == ep["ticks"]
    grasps = [e for e in ep["gripper_events"] if e["kind"] == "grasp"]
    assert [next(iter(g["near"])) for g in grasps] == ["large_bowl", "small_bowl", "cup_a"]
    cup = grasps[-1]
    assert cup["arm"] == "right" and max(abs(v) for v in cup["near"]["cup_a"][:2]) < 0.01  # closed over the cup
    assert all(g["expert_cm"] < 2 for g in grasps)  # where the expert planned to close
    assert ep["layout"]["cup_a"] and {k: v["on_target"] for k, v in doc["summary"]["first_grasp"].items()} == {
        "large bowl": 1, "small bowl": 1, "cup": 1}


def test_a_flow_checkpoint_is_probed_from_its_cameras(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    assert cli.main(["cerebellum", "probe", "--checkpoint", str(checkpoint), "--seed-start", "1500",
                     "--episodes", "2", "--ticks", "25", "--horizon", "10", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert [e["seed"] for e in doc["episodes"]] == [1500, 1501] and doc["summary"]["episodes"] == 2
    assert all(e["ticks"] == 25 and not e["success"] for e in doc["episodes"])
    assert doc["options"]["checkpoint"] == str(checkpoint)
