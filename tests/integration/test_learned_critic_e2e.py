"""The committed learned Critic (``models/critic/tiny``, florence2 backend) driving the Tri-System on the twin: the
Fallen push must preempt the running subtask with ``<aci>`` within 10 frames. Seeds the Critic never saw
(training used 100-116 and 600-616, evaluation 1000-1001)."""

from __future__ import annotations

import pytest

from robot_agent.twin import scenarios
from trisystem import vocabulary

pytestmark = pytest.mark.slow
CONTROL_HZ = 20
SEEDS = (2000, 2001, 2002)


@pytest.mark.parametrize("seed", SEEDS)
def test_learned_critic_preempts_the_push_within_10_frames(learned_runtime, seed: int) -> None:
    push = scenarios.generate("fallen", seed).push
    assert push is not None
    # the push comes at push.time at the earliest (once the cup is free); stop a few seconds after it
    ep = learned_runtime.run("fallen", "tri", seed=seed, time_limit_s=push.time + 10.0)
    pushed_at = learned_runtime.robot.env.push_started_at
    assert pushed_at is not None, "the push never happened"
    anomalies = [r for r in ep.of_type("trigger") if r["trigger"] == "anomaly"]
    before = [r for r in anomalies if r["sim_time"] < pushed_at]
    assert not before, f"<aci> preemption(s) before the push at {pushed_at:.2f} s: {before}"
    assert anomalies, f"no <aci> preemption after the push at {pushed_at:.2f} s"
    delay = (anomalies[0]["sim_time"] - pushed_at) * CONTROL_HZ
    assert delay <= 10, f"first <aci> preemption {delay:.0f} frames after the push"
    assert anomalies[0]["memory"] == vocabulary.load().memory_accident
