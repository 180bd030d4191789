"""Speed of the tidy-desk twin: control steps per second with the three 224² cameras rendered and with rendering
off, on one pinned core, for several bag resolutions and solver settings (the trade-off table of the twin README).

As in ``bench``: a step is one 50 ms control period followed by ``observe()``, and every rate is given per wall
second and per CPU second of this process. The replayed motion is the same for every setting: the left arm goes
from home to the bag's mouth, presses its fingers onto the bag, closes them and lifts (the bag, its self-contacts
and the finger contacts all in play).

Run: ``python -m robot_agent.twin.tidy_bench``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from robot_agent.twin import rotations, tidy_desk  # noqa: E402
from robot_agent.twin.bench import one_core  # noqa: E402
from robot_agent.twin.reach import Reacher  # noqa: E402
from robot_agent.twin.tidy_env import TidyDeskEnv, TidyEnvConfig  # noqa: E402

SCENARIO = "flat"
SEED = 0
STEPS = 80
REAL_TIME_HZ = 20.0

_BASE = tidy_desk.TidyDeskConfig()
SETTINGS: dict[str, tuple[tidy_desk.TidyDeskConfig, tidy_desk.SolverConfig]] = {
    "5x6 self-contacts, CG 100 (default)": (_BASE, tidy_desk.SolverConfig()),
    "5x6 self-contacts, CG 30": (_BASE, tidy_desk.SolverConfig("CG", 30)),
    "5x6 self-contacts, Newton 100": (_BASE, tidy_desk.SolverConfig("Newton", 100)),
    "5x6 no self-contacts, CG 100": (dataclasses.replace(_BASE, bag=dataclasses.replace(_BASE.bag, selfcollide="none")),
                                     tidy_desk.SolverConfig()),
    "7x8 self-contacts, CG 100": (dataclasses.replace(_BASE, bag=dataclasses.replace(_BASE.bag, nx=7, ny=8)),
                                  tidy_desk.SolverConfig()),
}


def motion(env: TidyDeskEnv) -> list[np.ndarray]:
    """The replayed actions for ``env``'s current layout."""
    reach = Reacher()
    heading = env.layout.bag[2]
    edge = env.bag_vertices()[env.mesh.mouth_top[len(env.mesh.mouth_top) // 2]]
    rot = rotations.top_down(heading)
    above = edge + np.array([0.0, 0.0, 0.1])
    press = np.array([edge[0], edge[1], 0.026])
    acts = reach.move(env.state(), "left", above, rot, 1.0, 0.2)
    acts += reach.move(acts[-1], "left", press, rot, 1.0, 0.08)
    acts += [reach.move(acts[-1], "left", press, rot, 0.0, 0.1)[-1]] * 8
    acts += reach.move(acts[-1], "left", above, rot, 0.0, 0.08)
    return (acts * (STEPS // len(acts) + 1))[:STEPS]


def _rate(env: TidyDeskEnv, actions: list[np.ndarray]) -> tuple[float, float]:
    env.reset(SCENARIO, SEED)
    env.observe()  # the first render initializes the GL context: not part of the steady state
    w0, c0 = time.perf_counter(), time.process_time()
    for a in actions:
        env.step(a)
        env.observe()
    return len(actions) / (time.perf_counter() - w0), len(actions) / max(time.process_time() - c0, 1e-9)


def run() -> dict[str, dict[str, float]]:
    """Measure every setting; print and return the table."""
    out: dict[str, dict[str, float]] = {}
    with one_core() as core:
        for name, (desk, solver) in SETTINGS.items():
            row: dict[str, float] = {}
            for render in (True, False):
                env = TidyDeskEnv(TidyEnvConfig(render=render, desk=desk, solver=solver))
                try:
                    env.reset(SCENARIO, SEED)
                    wall, cpu = _rate(env, motion(env))
                finally:
                    env.close()
                key = "rendered_3x224" if render else "no_render"
                row[f"steps_per_s_{key}"] = round(wall, 1)
                row[f"steps_per_cpu_s_{key}"] = round(cpu, 1)
            row["bag_vertices"] = int(tidy_desk.bag_mesh(desk.bag).points.shape[0])
            out[name] = row
            print(f"{name:40s} rendered {row['steps_per_s_rendered_3x224']:6.1f} / "
                  f"{row['steps_per_cpu_s_rendered_3x224']:6.1f}   no render {row['steps_per_s_no_render']:6.1f} / "
                  f"{row['steps_per_cpu_s_no_render']:6.1f}   (wall / CPU, core {core}; goal >= {REAL_TIME_HZ:.0f})",
                  flush=True)
    return out


if __name__ == "__main__":
    figures = run()
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump(figures, f, indent=2)
