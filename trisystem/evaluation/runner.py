"""Closed-loop evaluations from the command line: their options (``add_episode_arguments``), the stack they run on
(``stack_config``), and ``run_episodes``, which runs and reports one mode's episodes (``closed_loop``). Every
evaluation command (``eval episodes``, ``eval table1``, the learned models' ``eval`` and ``closed-loop``) is built
on it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from trisystem.launcher import Stack, StackConfig

EVAL_SEED_START = 2000  # closed-loop seeds: no trainer sees them (training 0-99, the Critic's held-out set 1000+)
END_AFTER_SUCCESS_S = 3.0  # the evaluator ends an episode this long after the twin shows the task done


def add_episode_arguments(p: argparse.ArgumentParser, scenarios: bool = True) -> None:
    """The options of a closed-loop evaluation (``scenarios``: with ``--scenario``, ``--episodes``, ``--mode`` and
    ``--json``, which ``eval table1`` sets its own way)."""
    if scenarios:
        p.add_argument("--scenario", nargs="+", default=["ordered", "scattered", "left_cup", "fallen"])
        p.add_argument("--episodes", type=int, default=20, help="per scenario")
        p.add_argument("--mode", default="tri", choices=("tri", "dual", "single"))
        p.add_argument("--json", required=True)
    p.add_argument("--seed-start", type=int, default=EVAL_SEED_START)
    p.add_argument("--time-limit", type=float, default=120.0, help="seconds per episode (simulated on the sim clock)")
    p.add_argument("--clock", default="sim", choices=("sim", "wall"),
                   help="sim (default): the twin advances only when the agent executes a tick, so the result does not "
                   "depend on the machine's load; wall: real time at the control rate")
    p.add_argument("--critic-every", type=int, default=1, help="sim clock: the Critic judges every n-th tick's frame")
    p.add_argument("--charge", default="zero", choices=("zero", "measured"),
                   help="sim clock: ticks a Brain or Cerebellum answer costs: zero (repeatable), or its measured "
                   "model time")
    p.add_argument("--end-after-success", type=float, default=END_AFTER_SUCCESS_S, metavar="S",
                   help="end an episode once the twin has shown the task done for S seconds (default %(default)s)")
    p.add_argument("--robots", type=int, default=1, help="twin agents running episodes side by side on one stack")
    p.add_argument("--runs", default="", help="keep each episode's run folder here and resume from it")
    p.add_argument("--reports", action="store_true", help="also write each episode's head video and timeline")
    p.add_argument("--quiet", action="store_true")


def add_model_arguments(p: argparse.ArgumentParser, default_checkpoint: str, option_example: str) -> None:
    """``--checkpoint`` and ``--option KEY=VALUE`` of the learned backend an evaluation measures."""
    p.add_argument("--checkpoint", default="", help=f"default: {default_checkpoint}")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help=f"backend option, e.g. {option_example}")


def model_options(args: argparse.Namespace) -> tuple[str, ...]:
    """The backend options of ``add_model_arguments``: the checkpoint as an absolute path, then each ``--option``."""
    checkpoint = (f"checkpoint={Path(args.checkpoint).resolve()}",) if args.checkpoint else ()
    return checkpoint + tuple(args.option)


def clock_settings(args: argparse.Namespace) -> dict[str, Any]:
    """How an evaluation's episodes are timed and ended, as its results state it."""
    return {"clock": args.clock, "charge": args.charge if args.clock == "sim" else None,
            "critic_every": args.critic_every if args.clock == "sim" else None,
            "end_after_success_s": args.end_after_success, "time_limit_s": args.time_limit, "robots": args.robots}


def stack_config(args: argparse.Namespace, backends: dict[str, tuple[str | None, tuple[str, ...]]],
                 orchestrator_args: tuple[str, ...] = ()) -> StackConfig:
    """The stack an evaluation runs on: ``backends`` ({service: (backend, options)}), ``args``' robots and clock,
    the orchestrator's timing options and ``orchestrator_args``, on free loopback ports."""
    from trisystem.launcher import StackConfig, free_ports

    timing = ("--critic-every", str(args.critic_every), "--charge", args.charge,
              "--end-after-success", str(args.end_after_success), *(() if args.reports else ("--no-report",)))
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    return StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                       critic_port=critic, robot_id="eval", robots=args.robots, clock=args.clock,
                       brain_backend=backends["brain"][0], brain_options=backends["brain"][1],
                       cerebellum_backend=backends["cerebellum"][0], cerebellum_options=backends["cerebellum"][1],
                       critic_backend=backends["critic"][0], critic_options=backends["critic"][1],
                       orchestrator_args=(*timing, *orchestrator_args))


def run_episodes(args: argparse.Namespace, backends: dict[str, tuple[str | None, tuple[str, ...]]],
                 orchestrator_args: tuple[str, ...] = (), stack: Stack | None = None) -> dict:
    """Run the episodes ``args`` name with ``backends`` and extra orchestrator options (on ``stack``, made by
    ``stack_config`` from the same arguments, when given); write the report to ``--json``, print its table and
    return it."""
    from trisystem.evaluation import closed_loop

    config = stack.config if stack is not None else stack_config(args, backends, orchestrator_args)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    settings = {
        "backends": {"brain": config.brain()[0], "cerebellum": config.cerebellum()[0],
                     "critic": config.critic()[0]},
        "options": {k: list(v[1]) for k, v in backends.items()}, "mode": args.mode, "seeds": seeds,
        "orchestrator_args": list(orchestrator_args), **clock_settings(args)}
    episodes_dir = Path(args.runs) if args.runs else None
    if episodes_dir is not None:
        _check_settings(episodes_dir, settings)
    outcomes = closed_loop.run(config, args.scenario, seeds, mode=args.mode, time_limit_s=args.time_limit,
                               progress=not args.quiet, episodes_dir=episodes_dir,
                               wall_timeout_s=None if args.clock == "sim" else args.time_limit + 120, stack=stack)
    doc = closed_loop.report(outcomes, settings)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    if not args.quiet:
        print(json.dumps(doc["table"], indent=2))
    return doc


def _check_settings(episodes_dir: Path, settings: dict[str, Any]) -> None:
    """An episodes folder holds one evaluation's episodes: resuming it with other settings is refused."""
    path = episodes_dir / "settings.json"
    kept = {k: v for k, v in settings.items() if k not in ("seeds", "robots")}  # more seeds or robots may resume
    if path.exists():
        before = json.loads(path.read_text())
        if before != kept:
            changed = sorted(k for k in set(before) | set(kept) if before.get(k) != kept.get(k))
            raise SystemExit(f"{episodes_dir} holds an evaluation with other settings ({', '.join(changed)}); "
                             "choose another --runs folder")
    else:
        episodes_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(kept, indent=2) + "\n")
