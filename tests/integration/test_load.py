"""Load (issue 18, item 6): robots on one ``trisystem up`` at 20 Hz. Two steps of ``trisystem eval load`` (one
robot, then two) with the oracle backends: every robot ticks at 20 Hz through the window, the figures add up (frames,
Critic verdicts, CPU), and the frame path carries each server only the cameras its card names: the oracle Brain,
Critic and scripted Cerebellum read none, so they are sent no frame at all.

Whether a step *holds* (period error p99 within 5 ms) depends on the machine's load, so it is reported by
``trisystem eval load`` and kept in results/reliability/load.json, not asserted here.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trisystem.evaluation.load import LoadConfig, run_load

ORACLES = ("--brain-backend", "oracle", "--cerebellum-backend", "scripted", "--critic-backend", "oracle")
FRAME_BYTES = 3 * 224 * 224 * 3  # three raw 224² RGB frames


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_robots_on_one_stack_tick_and_oracles_get_no_frames(tmp_path: Path) -> None:
    figures = run_load(LoadConfig(home=tmp_path, max_robots=2, seconds=10.0, warmup_s=2.0, backends=ORACLES))
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    assert figures["error"] is None, figures["error"]
    steps = figures["steps"]
    assert [s["robots"] for s in steps] == [1, 2][:len(steps)] and steps
    for step in steps:
        assert step["left_behind"] == []
        for robot, r in step["per_robot"].items():
            assert 0.8 * 20 * step["seconds"] <= r["ticks"] <= 1.1 * 20 * step["seconds"], (robot, r)
            assert r["frames"] > 0 and r["critic_verdicts"] > 0, (robot, r)
        bytes_per_tick = step["frame_bytes_per_tick"]
        assert bytes_per_tick["brain"] == bytes_per_tick["cerebellum"] == bytes_per_tick["critic"] == 0, step
        frames = sum(r["frames"] for r in step["per_robot"].values())
        ticks = sum(r["ticks"] for r in step["per_robot"].values())
        assert bytes_per_tick["agent"] == pytest.approx(FRAME_BYTES * frames / ticks, rel=0.01), step
        assert step["orchestrator_cpu_ms_per_frame"] > 0
