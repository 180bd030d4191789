"""Speed of the tidy-desk twin: control steps per second with the three 224² cameras rendered and with rendering
off, on one pinned core, for several bag resolutions and solver settings (the trade-off table of the twin README).

As in ``bench``: a step is one 50 ms control period followed by ``observe()``, and every rate is given per wall
second and per CPU second of this process (the median of ``REPEATS`` interleaved runs). The replayed motion is the
same for every setting: ``tidy_expert.open_bag`` from home (the left arm pinches the bag's top layer and lifts it,
the mouth opens) and a hold, so the bag's self-contacts and the finger contacts are all in play. The tableware
twin replays the same arm motion as a reference.

Run: ``python -m robot_agent.twin.tidy_bench``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from robot_agent.twin import tidy_desk, tidy_expert  # noqa: E402
from robot_agent.twin.bench import one_core  # noqa: E402
from robot_agent.twin.env import TablewareEnv, TwinConfig  # noqa: E402
from robot_agent.twin.reach import Reacher  # noqa: E402
from robot_agent.twin.tidy_env import TidyDeskEnv, TidyEnvConfig  # noqa: E402

SCENARIO = "flat"
SEED = 0
STEPS = 100
REPEATS = 3
REAL_TIME_HZ = 20.0

_BASE = tidy_desk.TidyDeskConfig()


def _bag(**changes: object) -> tidy_desk.TidyDeskConfig:
    return dataclasses.replace(_BASE, bag=dataclasses.replace(_BASE.bag, **changes))


SETTINGS: dict[str, tuple[tidy_desk.TidyDeskConfig, tidy_desk.SolverConfig]] = {
    "5x6, self-contacts, CG, 2.5 ms (default)": (_BASE, tidy_desk.SolverConfig()),
    "5x6, self-contacts, CG, 2 ms": (_BASE, tidy_desk.SolverConfig(timestep=0.002)),
    "5x6, self-contacts, Newton, 2.5 ms": (_BASE, tidy_desk.SolverConfig("Newton", 100)),
    "5x6, no self-contacts, CG, 2.5 ms": (_bag(selfcollide="none"), tidy_desk.SolverConfig()),
    "4x5, self-contacts, CG, 2.5 ms": (_bag(nx=4, ny=5), tidy_desk.SolverConfig()),
    "6x7, self-contacts, CG, 2.5 ms": (_bag(nx=6, ny=7), tidy_desk.SolverConfig()),
}
TABLEWARE = "tableware twin, same arm motion (reference)"


def motion(env: TidyDeskEnv) -> list[np.ndarray]:
    """The replayed actions for ``env``'s current layout: open the bag, then hold it open."""
    acts = tidy_expert.open_bag(Reacher(), env.state(), env.bag_vertices(), env.mesh, env.layout.bag[2])
    return (acts + [acts[-1]] * STEPS)[:STEPS]


def _rate(env: TidyDeskEnv | TablewareEnv, actions: list[np.ndarray]) -> tuple[float, float]:
    env.observe()  # the first render initializes the GL context: not part of the steady state
    w0, c0 = time.perf_counter(), time.process_time()
    for a in actions:
        env.step(a)
        env.observe()
    return len(actions) / (time.perf_counter() - w0), len(actions) / max(time.process_time() - c0, 1e-9)


def run() -> dict[str, dict[str, float]]:
    """Measure every setting (and the tableware reference); print and return the table."""
    probe = TidyDeskEnv(TidyEnvConfig(render=False))
    probe.reset(SCENARIO, SEED)
    actions = motion(probe)
    probe.close()
    samples: dict[tuple[str, bool], list[tuple[float, float]]] = {}
    with one_core() as core:
        for _ in range(REPEATS):
            for render in (True, False):
                for name, (desk, solver) in SETTINGS.items():
                    env = TidyDeskEnv(TidyEnvConfig(render=render, desk=desk, solver=solver))
                    try:
                        env.reset(SCENARIO, SEED)
                        samples.setdefault((name, render), []).append(_rate(env, actions))
                    finally:
                        env.close()
                ref = TablewareEnv(TwinConfig(render=render))
                try:
                    ref.reset("ordered", 0)
                    samples.setdefault((TABLEWARE, render), []).append(_rate(ref, actions))
                finally:
                    ref.close()
    out: dict[str, dict[str, float]] = {}
    for name in (*SETTINGS, TABLEWARE):
        row: dict[str, float] = {}
        for render in (True, False):
            key = "rendered_3x224" if render else "no_render"
            wall, cpu = (statistics.median(v) for v in zip(*samples[(name, render)], strict=True))
            row[f"steps_per_s_{key}"] = round(wall, 1)
            row[f"steps_per_cpu_s_{key}"] = round(cpu, 1)
        out[name] = row
        print(f"{name:46s} rendered {row['steps_per_s_rendered_3x224']:6.1f} / "
              f"{row['steps_per_cpu_s_rendered_3x224']:6.1f}   no render {row['steps_per_s_no_render']:6.1f} / "
              f"{row['steps_per_cpu_s_no_render']:6.1f}   (wall / CPU, core {core}; goal >= {REAL_TIME_HZ:.0f})",
              flush=True)
    return out


if __name__ == "__main__":
    figures = run()
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump(figures, f, indent=2)
