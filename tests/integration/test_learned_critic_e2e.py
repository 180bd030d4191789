"""The committed learned Critic (``models/critic/tiny``, florence2 backend) driving the Tri-System on the twin: the
Fallen push must preempt the running subtask with ``<aci>`` within 10 frames. Seeds the Critic never saw (training
used 100-116 and 600-616, evaluation 1000-1001). A learned model is held to a rate, not to every seed: at least 4 of
5 pushes are caught cleanly (the Critic was not already firing in the half second before the push)."""

from __future__ import annotations

import pytest

from robot_agent.twin import scenarios
from trisystem import vocabulary

pytestmark = pytest.mark.slow
CONTROL_HZ = 20
WINDOW = 10  # frames
SEEDS = (2000, 2001, 2002, 2003, 2004)


def test_learned_critic_preempts_the_push_within_10_frames(learned_runtime) -> None:
    memory = vocabulary.load().memory_accident
    rows = []
    for seed in SEEDS:
        push = scenarios.generate("fallen", seed).push
        assert push is not None
        # the push comes at push.time at the earliest (once the cup is free); stop a few seconds after it
        ep = learned_runtime.run("fallen", "tri", seed=seed, time_limit_s=push.time + 10.0)
        pushed_at = learned_runtime.robot.env.push_started_at
        assert pushed_at is not None, f"seed {seed}: the push never happened"
        frames = [(r["sim_time"] - pushed_at) * CONTROL_HZ for r in ep.of_type("trigger") if r["trigger"] == "anomaly"]
        assert all(r["memory"] == memory for r in ep.of_type("trigger") if r["trigger"] == "anomaly")
        after = [f for f in frames if f >= 0]
        rows.append({"seed": seed, "delay_frames": after[0] if after else None,
                     "just_before": sum(1 for f in frames if -WINDOW <= f < 0),
                     "before_push": sum(1 for f in frames if f < 0)})
    caught = [r for r in rows if r["delay_frames"] is not None and r["delay_frames"] <= WINDOW and not r["just_before"]]
    print("\n".join(str(r) for r in rows))
    assert len(caught) >= 4, rows
