"""Scheduler decision overhead per critic tick (goal p99 <= 0.5 ms).

Times ``Scheduler.on_verdict`` alone (the pure Algorithm 1 step the critic loop runs per verdict) over a synthetic
stream like a real episode's: rising progress with jitter, plateaus that reach the stagnation limit, an occasional
``<aci>``, a few "no verdict" answers, and the Brain's answer after each trigger.
"""

from __future__ import annotations

import random
import time
from typing import Any

import numpy as np

from orchestrator.scheduler import Mode, Scheduler
from trisystem.progress import bin_to_value
from trisystem.verdict import Verdict
from trisystem.vocabulary import load


def _stream(n: int, seed: int) -> list[Verdict]:
    rng = random.Random(seed)
    verdicts: list[Verdict] = []
    b = 0
    stuck = 0  # ticks left in a plateau (the policy is stuck: no new V_max)
    while len(verdicts) < n:
        r = rng.random()
        if stuck == 0 and r < 0.001:
            stuck = 250
        if r < 0.002:
            verdicts.append(Verdict(kind="anomaly", text="<aci>"))
            b = 0
        elif r < 0.004:
            verdicts.append(Verdict(kind="no_verdict", text="?"))
        else:
            if stuck:
                stuck -= 1
            elif rng.random() < 0.6:
                b = min(100, b + 1)
            jittered = max(0, min(100, b + (rng.randint(-2, 0) if stuck else rng.randint(-2, 2))))
            verdicts.append(Verdict(kind="progress", text=str(jittered), value=bin_to_value(jittered), bin=jittered))
            if jittered >= 97:
                b = 0
    return verdicts


def run(ticks: int = 200_000, seed: int = 0) -> dict[str, Any]:
    """Per-tick decision time of ``Scheduler.on_verdict``: p50 / p99 / max in ms, triggers seen."""
    vocab = load()
    subtasks = [s.text for s in vocab.subtasks]
    stream = _stream(ticks, seed)
    sched = Scheduler(vocab, Mode.TRI)
    sched.start()
    sched.on_brain_answer(subtasks[0])
    times = np.empty(len(stream), dtype=np.int64)
    clock = time.perf_counter_ns
    for i, verdict in enumerate(stream):
        t0 = clock()
        decision = sched.on_verdict(verdict)
        times[i] = clock() - t0
        if decision.trigger is not None:
            sched.on_brain_answer(subtasks[i % len(subtasks)])
    ms = times / 1e6
    result: dict[str, Any] = {
        "ticks": len(stream),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        "triggers": dict(sched.triggers),
        "goal_p99_ms": 0.5,
    }
    result["goal_met"] = result["p99_ms"] <= result["goal_p99_ms"]
    print(f"scheduler decision per tick over {result['ticks']} ticks: p50 {result['p50_ms'] * 1e3:.2f} us, "
          f"p99 {result['p99_ms'] * 1e3:.2f} us, max {result['max_ms'] * 1e3:.1f} us "
          f"(goal p99 <= 0.5 ms: {'met' if result['goal_met'] else 'NOT met'}); triggers {result['triggers']}",
          flush=True)
    return result


if __name__ == "__main__":
    run()
