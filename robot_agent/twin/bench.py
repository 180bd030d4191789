"""Twin benchmark: control steps per second with three 224² cameras rendered and with rendering off, on one core,
and collection throughput (expert + rendering + video encoding + parquet) in episodes per minute.

The step rates replay one expert episode's recorded actions, so both runs do the same physics (arms moving,
grasps, contacts): a step is one 50 ms control period (``env.step``) followed by ``env.observe()``, which renders
the three cameras when rendering is on. The expert's own planning cost is reported separately.

Every rate is given twice: per wall-clock second, and per CPU second of this process (all its threads, on the
one pinned core). On a shared machine the wall rate shows the contention; the CPU rate is what one dedicated core
would give.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

SCENARIO = "ordered"
SEED = 0
MAX_REPLAY_STEPS = 400
COLLECT_EPISODES = 2
REAL_TIME_HZ = 20.0


@contextlib.contextmanager
def one_core() -> Iterator[int]:
    """Pin this process to one CPU (the first it may use) for the duration; yields the core's number."""
    before = os.sched_getaffinity(0)
    core = min(before)
    os.sched_setaffinity(0, {core})
    try:
        yield core
    finally:
        os.sched_setaffinity(0, before)


@contextlib.contextmanager
def _clock() -> Iterator[list[float]]:
    """Measure wall and process CPU seconds of the block: yields a list that receives [wall, cpu]."""
    out: list[float] = []
    w0, c0 = time.perf_counter(), time.process_time()
    yield out
    out.extend([time.perf_counter() - w0, time.process_time() - c0])


def _rates(n: float, clock: list[float]) -> tuple[float, float]:
    return n / clock[0], n / max(clock[1], 1e-9)


def _expert_actions() -> tuple[np.ndarray, tuple[float, float], bool]:
    """Actions of one expert episode (rendering off), the expert loop's steps per second, and its success."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig
    from robot_agent.twin.episode import run_expert_episode

    actions: list[np.ndarray] = []
    env = TablewareEnv(TwinConfig(render=False))
    try:
        with _clock() as c:
            result = run_expert_episode(env, SCENARIO, SEED, on_step=lambda s: actions.append(np.asarray(s.action)))
    finally:
        env.close()
    return np.stack(actions), _rates(len(actions), c), bool(result.success)


def _replay_rate(actions: np.ndarray, render: bool) -> tuple[float, float]:
    from robot_agent.twin.env import TablewareEnv, TwinConfig

    env = TablewareEnv(TwinConfig(render=render))
    try:
        env.reset(SCENARIO, SEED)
        env.observe()  # first render initializes the GL context; not part of the steady state
        steps = actions[:MAX_REPLAY_STEPS]
        with _clock() as c:
            for a in steps:
                env.step(a)
                env.observe()
        return _rates(len(steps), c)
    finally:
        env.close()


def run() -> dict:
    """Measure and print the twin's figures; returns them (the lead writes them to JSON)."""
    from robot_agent.twin.cli import collect

    with one_core() as core:
        actions, expert, expert_success = _expert_actions()
        rendered = _replay_rate(actions, render=True)
        unrendered = _replay_rate(actions, render=False)
        with tempfile.TemporaryDirectory() as tmp, _clock() as c:
            summary = collect(Path(tmp) / "ds", (SCENARIO,), COLLECT_EPISODES, seed_start=SEED, progress=False)
    episodes_per_min = _rates(summary.episodes * 60, c)
    frames_per_s = _rates(summary.frames, c)
    figures = {
        "core": core,
        "scenario": SCENARIO,
        "replay_steps": int(min(len(actions), MAX_REPLAY_STEPS)),
        "steps_per_s_rendered_3x224": round(rendered[0], 2),
        "steps_per_cpu_s_rendered_3x224": round(rendered[1], 2),
        "steps_per_s_no_render": round(unrendered[0], 2),
        "steps_per_cpu_s_no_render": round(unrendered[1], 2),
        "expert_steps_per_s_no_render": round(expert[0], 2),
        "expert_steps_per_cpu_s_no_render": round(expert[1], 2),
        "expert_episode_steps": int(len(actions)),
        "expert_episode_success": expert_success,
        "collect_episodes": summary.episodes,
        "collect_frames": summary.frames,
        "collect_successes": summary.success,
        "collect_episodes_per_min": round(episodes_per_min[0], 3),
        "collect_episodes_per_cpu_min": round(episodes_per_min[1], 3),
        "collect_frames_per_s": round(frames_per_s[0], 2),
        "collect_frames_per_cpu_s": round(frames_per_s[1], 2),
    }
    f = figures
    print(f"twin benchmark (pinned to core {core}; per wall second / per CPU second of this process)")
    print(f"  control steps/s, 3 cameras 224² rendered: {f['steps_per_s_rendered_3x224']:8.1f} / "
          f"{f['steps_per_cpu_s_rendered_3x224']:8.1f}   (goal >= {REAL_TIME_HZ:.0f}, real time)")
    print(f"  control steps/s, rendering off:           {f['steps_per_s_no_render']:8.1f} / "
          f"{f['steps_per_cpu_s_no_render']:8.1f}")
    print(f"  expert loop steps/s, rendering off:       {f['expert_steps_per_s_no_render']:8.1f} / "
          f"{f['expert_steps_per_cpu_s_no_render']:8.1f}   ({f['expert_episode_steps']} steps, "
          f"{'success' if expert_success else 'failed'})")
    print(f"  collection episodes/min:                  {f['collect_episodes_per_min']:8.2f} / "
          f"{f['collect_episodes_per_cpu_min']:8.2f}   ({f['collect_episodes']} episodes, "
          f"{f['collect_frames']} frames)")
    return figures


if __name__ == "__main__":
    run()
