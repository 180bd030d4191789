"""Faults, counted (issue 18, item 5): through ``trisystem up`` and its supervisor, each model server is SIGKILLed at
random ticks of twin episodes (10 times each) and the orchestrator 5 times; the robot holds within one tick of its
buffer running dry, executes no action of a stale epoch, every process comes back and answers again, and every
episode without an orchestrator kill succeeds.

Real processes on free loopback ports, the oracle Brain and Critic and the scripted Cerebellum, the wall clock
(``trisystem.evaluation.chaos``; ``trisystem eval chaos`` prints the same figures). ``TRISYSTEM_CHAOS_KILLS`` and
``TRISYSTEM_CHAOS_ORCHESTRATOR_KILLS`` lower the counts for a short run while developing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from trisystem.evaluation.chaos import SERVERS, ChaosConfig, run_chaos

KILLS = int(os.environ.get("TRISYSTEM_CHAOS_KILLS", "10"))
ORCHESTRATOR_KILLS = int(os.environ.get("TRISYSTEM_CHAOS_ORCHESTRATOR_KILLS", "5"))
MAX_S = 1200.0  # the whole run, bounded (5.5 min at the full counts on 2 loaded cores)
RECOVERY_BOUND_S = 20.0  # restart -> first good answer, on a loaded 2-core machine


@pytest.mark.slow
@pytest.mark.timeout(1300)  # above the run's own bound (max_s), which still leaves the figures and cleans up
def test_killed_servers_and_orchestrator_come_back_and_the_robot_holds_safely(tmp_path: Path) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    figures = run_chaos(ChaosConfig(home=tmp_path, kills=KILLS, orchestrator_kills=ORCHESTRATOR_KILLS,
                                    max_s=MAX_S))
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    assert figures["error"] is None, figures["error"]
    assert figures["left_behind"] == []

    kills = figures["kills"]
    for target, n in [*((s, KILLS) for s in SERVERS), ("orchestrator", ORCHESTRATOR_KILLS)]:
        k = kills[target]
        assert k["kills"] == k["restarted"] == k["serving_again"] == n, (target, k)
        assert k["answered"] == k["noticed"], (target, k)  # every failure the stack saw, it recovered from
        if k["answered"]:
            assert k["answer_s"]["max"] < RECOVERY_BOUND_S, (target, k)
    # The orchestrator (the agent's link) is missed at once, the Critic (20 Hz) too unless its kill falls in the last
    # moments of an episode (measured: one killed in the episode's last tick, while a Brain outage held the Critic
    # loop, saw no call before the episode ended); a Cerebellum killed in the last seconds may see no call either.
    assert kills["orchestrator"]["noticed"] == kills["orchestrator"]["kills"], kills["orchestrator"]
    assert kills["critic"]["noticed"] >= kills["critic"]["kills"] - 1, kills["critic"]
    assert kills["cerebellum"]["noticed"] >= KILLS // 2, kills["cerebellum"]

    holds = figures["holds"]
    assert holds["holds"] >= kills["critic"]["noticed"] + ORCHESTRATOR_KILLS, holds  # each of those holds the robot
    assert holds["late"] == 0, holds
    assert holds["moved_while_held"] == 0, holds
    stale = figures["stale_epoch_actions"]
    assert stale["executed"] > 0 and stale["stale"] == 0, stale

    for episode in figures["episodes"]["list"]:
        expected = "interrupted" if "orchestrator" in episode["kills"] else "succeeded"
        assert episode["state"] == expected, episode
