"""``trisystem cerebellum probe``: a Cerebellum backend on the twin in one process, the twin's truth naming the
subtask (the oracle Brain's rule, no Critic, no stagnation resets), so that System One is seen on its own and fast
(no servers, no frames on the wire, no clock to keep).

Per episode it reports the layout, when each goal first held, the cups that fell, and every grasp and release the
policy commanded: where its grasp site was, how far it was from where the scripted expert closes on the nearest
object its subtask names (a cup from above, a bowl at its rim), and, for the objects within 8 cm, where they lay
from it. That is where a policy's errors show: a grasp closed above or beside its object, a bowl let go off its
target. The summary gives, per subtask, how far the first grasp landed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trisystem.intervals import wilson

NEAR = 0.08  # m: objects reported beside a grasp or release
ON_TARGET = 0.02  # m: a first grasp closer than this to where the expert closes counts as on its object


def goal_names() -> dict[str, str]:
    """Each goal subtask of the task's vocabulary by the name the probe reports it under ("large bowl", ...)."""
    from trisystem import vocabulary

    return {s.text: s.object.replace("_", " ") for s in vocabulary.load().subtasks if not s.recovery}


@dataclass(frozen=True)
class ProbeConfig:
    """What one probe runs: the scenario, the seeds, the actions executed per chunk and the episode's length."""

    scenario: str = "ordered"
    seeds: tuple[int, ...] = (1500,)
    executed: int = 10  # actions of each chunk executed before the next request, as the runtime's low water
    horizon: int = 20
    ticks: int = 1600  # control steps (80 s at 20 Hz)

    def __post_init__(self) -> None:
        if not 1 <= self.executed <= self.horizon or self.ticks < 1 or not self.seeds:
            raise ValueError(f"need 1 <= executed ({self.executed}) <= horizon ({self.horizon}), ticks >= 1 "
                             f"({self.ticks}) and at least one seed")


@dataclass
class EpisodeProbe:
    """One probed episode."""

    seed: int
    layout: dict[str, list[float]] = field(default_factory=dict)  # object -> position at the start
    success: bool = False
    ticks: int = 0
    goals: dict[str, int] = field(default_factory=dict)  # goal -> first tick it held
    cups_fallen: int = 0  # times a cup went down
    switches: list[tuple[int, str]] = field(default_factory=list)
    gripper_events: list[dict[str, Any]] = field(default_factory=list)


def _positions(truth: Any) -> dict[str, np.ndarray]:
    return {o.name: np.asarray(o.position) for o in truth.objects}


def probe_episode(env: Any, act: Any, seed: int, cfg: ProbeConfig) -> EpisodeProbe:
    """Run one episode: ``act(observation, subtask, horizon, seed)`` returns an (H, 14) chunk."""
    from robot_agent.twin.expert import ExpertPlanner
    from robot_agent.twin.scene import ARMS
    from services.cerebellum.flow.processor import GRIPPERS
    from trisystem import vocabulary

    goals = goal_names()
    vocab = vocabulary.load()
    expert = ExpertPlanner(vocab=vocab)
    out = EpisodeProbe(seed)
    env.reset(cfg.scenario, seed)
    out.layout = {n: np.round(p, 3).tolist() for n, p in _positions(env.truth()).items()}
    chunk: np.ndarray | None = None
    i, prev_sub, prev_act, fallen = 0, "", None, set()
    for tick in range(cfg.ticks):
        truth = env.truth()
        now_fallen = set(truth.fallen_objects)
        out.cups_fallen += len({c for c in now_fallen - fallen if c.startswith("cup")})
        fallen = now_fallen
        for text in truth.completed_subtasks:
            out.goals.setdefault(goals.get(text, text), tick)
        if truth.task_success:
            out.success, out.ticks = True, tick
            return out
        sub = truth.subtask_in_progress  # the oracle Brain's answer, already in the annotated truth
        if sub != prev_sub:
            out.switches.append((tick, sub))
            prev_sub, chunk = sub, None
        if chunk is None or i >= cfg.executed:
            obs = env.observe()
            chunk, i = act(obs, sub, cfg.horizon, tick), 0
        a = chunk[i]
        if prev_act is not None:
            for arm, g in zip(ARMS, GRIPPERS, strict=True):
                if (prev_act[g] < 0.5) != (a[g] < 0.5):
                    site = env.grasp_sites()[arm]
                    positions = _positions(truth)
                    near = {n: np.round(p - site, 3).tolist() for n, p in positions.items()
                            if n != "plate" and np.linalg.norm(p[:2] - site[:2]) < NEAR}
                    target = vocab.get(sub).object if sub and sub != vocab.terminal else ""
                    off = [np.linalg.norm(site - expert.grasp_site(truth, n, arm, site)) for n in positions
                           if target and n.startswith(target) and n not in truth.fallen_objects]
                    out.gripper_events.append({"tick": tick, "arm": arm, "kind": "grasp" if a[g] < 0.5 else "release",
                                               "subtask": sub, "site": np.round(site, 3).tolist(), "near": near,
                                               "expert_cm": round(float(100 * min(off)), 1) if off else None})
        prev_act = a
        env.step(a)
        i += 1
    out.ticks = cfg.ticks
    out.success = bool(env.truth().task_success)
    return out


def probe(backend: Any, cfg: ProbeConfig, progress: bool = True) -> Iterator[EpisodeProbe]:
    """Each seed's episode with ``backend`` (a loaded Cerebellum backend) as System One."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig
    from services.cerebellum.backend import ActInput

    env = TablewareEnv(TwinConfig(image_size=224))

    def act(obs: Any, sub: str, horizon: int, tick: int) -> np.ndarray:
        return backend.act_batch([ActInput(obs, sub, horizon, seed=tick)])[0]

    try:
        for n, seed in enumerate(cfg.seeds):
            t0 = time.monotonic()
            ep = probe_episode(env, act, seed, cfg)
            if progress:
                print(f"[{n + 1}/{len(cfg.seeds)}] seed {seed}: {'success' if ep.success else 'failed'}, goals "
                      f"{ep.goals}, cups fallen {ep.cups_fallen} ({time.monotonic() - t0:.0f} s)", file=sys.stderr,
                      flush=True)
            yield ep
    finally:
        env.close()


def first_grasps(episodes: list[EpisodeProbe]) -> dict[str, dict[str, Any]]:
    """Per subtask: how far (cm) each episode's first grasp under it closed from where the expert closes on the
    nearest object the subtask names; the median, and how many were within ``ON_TARGET``."""
    out: dict[str, dict[str, Any]] = {}
    for text, name in goal_names().items():
        cm = [next((ev["expert_cm"] for ev in e.gripper_events if ev["kind"] == "grasp" and ev["subtask"] == text
                    and ev["expert_cm"] is not None), None) for e in episodes]
        seen = [c for c in cm if c is not None]
        out[name] = {"grasped": len(seen), "median_cm": float(np.median(seen)) if seen else None,
                     "on_target": int(sum(c < 100 * ON_TARGET for c in seen))}
    return out


def summarize(episodes: list[EpisodeProbe]) -> dict[str, Any]:
    """Successes and each goal reached, with Wilson 95 % intervals, the episodes in which a cup fell, and where the
    first grasp of each subtask landed."""
    n = len(episodes)
    k = sum(e.success for e in episodes)
    goals = {g: sum(g in e.goals for e in episodes) for g in goal_names().values()}
    return {"episodes": n, "success": k, "success_ci95": wilson(k, n),
            "goals": {g: {"reached": v, "ci95": wilson(v, n)} for g, v in goals.items()},
            "episodes_with_a_cup_fallen": sum(e.cups_fallen > 0 for e in episodes),
            "first_grasp": first_grasps(episodes)}


def command(args: argparse.Namespace) -> int:
    """The CLI: load the backend, probe every seed, print the summary, write the JSON."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (the scripted backend does)
    from services.cerebellum.backend import BACKENDS
    from services.common.backend import load_backend
    from trisystem.jsonable import json_safe

    options = dict(kv.split("=", 1) for kv in args.option)
    if args.checkpoint:
        options["checkpoint"] = args.checkpoint
    backend = load_backend(BACKENDS, args.backend, options)
    backend.load()
    cfg = ProbeConfig(scenario=args.scenario, seeds=tuple(range(args.seed_start, args.seed_start + args.episodes)),
                      executed=args.executed, horizon=args.horizon, ticks=args.ticks)
    episodes = list(probe(backend, cfg, progress=not args.quiet))
    doc = {"backend": args.backend, "options": options, "config": cfg.__dict__, "summary": summarize(episodes),
           "episodes": [e.__dict__ for e in episodes]}
    print(json.dumps(doc["summary"], indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(json_safe(doc), indent=1) + "\n")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The probe's options."""
    p.add_argument("--backend", default="flow", help="Cerebellum backend (flow, scripted, ...)")
    p.add_argument("--checkpoint", default="", help="the flow checkpoint (default: models/cerebellum/flow)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="backend option")
    p.add_argument("--scenario", default="ordered")
    p.add_argument("--seed-start", type=int, default=1500, help="development seeds start at 1500")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--executed", type=int, default=10, help="actions executed per chunk")
    p.add_argument("--horizon", type=int, default=20, help="the chunk length asked")
    p.add_argument("--ticks", type=int, default=1600, help="control steps per episode (20 Hz)")
    p.add_argument("--json", default="", help="write the episodes and the summary here")
    p.add_argument("--quiet", action="store_true")
