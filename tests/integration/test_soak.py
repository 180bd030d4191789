"""Time (issue 18, item 7): back-to-back episodes through one ``trisystem up``; no process of the stack grows in
open files or threads, none in memory beyond start-up noise, and nothing is left behind.

Real processes on free loopback ports with ``trisystem up``'s own backends (the learned Critic when committed), the
wall clock (``trisystem.evaluation.soak``). The committed figures come from ``trisystem eval soak`` at 50
episodes; this runs ``TRISYSTEM_SOAK_EPISODES`` (default 12) to keep the slow suite's time.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from trisystem.evaluation.soak import SoakConfig, run_soak

EPISODES = int(os.environ.get("TRISYSTEM_SOAK_EPISODES", "12"))
# A process's RSS swings by ~25 MiB over a cycle of the four scenarios (the orchestrator's), so over a dozen episodes
# only a gross leak shows; the 5 % goal is the 50-episode run's (results/reliability/soak.json).
RSS_NOISE_PCT = 15.0


@pytest.mark.slow
@pytest.mark.timeout(EPISODES * 240 + 300)
def test_back_to_back_episodes_leave_every_process_flat(tmp_path: Path) -> None:
    figures = run_soak(SoakConfig(home=tmp_path, episodes=EPISODES, baseline=min(5, EPISODES // 2)))
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    assert figures["error"] is None, figures["error"]
    assert figures["left_behind"] == []
    # Every episode ends as the system ends one (the learned Critic can leave a Left-cup episode to its time limit:
    # issue 15); none fails, degrades or is interrupted, which a crash or a lost link would cause.
    assert figures["episodes"] == EPISODES and set(figures["outcomes"]) <= {"succeeded", "timeout"}, figures
    assert figures["outcomes"].get("succeeded", 0) >= EPISODES // 2, figures["outcomes"]
    for name in ("up", "brain", "cerebellum", "critic", "orchestrator", "agent"):
        process = figures["processes"][name]
        assert process["restarts"] == 0, (name, process)
        for quantity in ("open_files", "threads"):
            assert process[quantity]["max"] <= process[quantity]["first"] + 2, (name, quantity, process)
        rss = process["rss_kib"]
        assert min(rss["growth_pct"], rss["trend_growth_pct"]) < RSS_NOISE_PCT, (name, rss)
