"""``trisystem eval episodes``: closed-loop episodes through the stack with any backends, scored from the twin's
trace records (``closed_loop``). The learned models' own ``eval`` commands are presets of it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

EVAL_SEED_START = 2000  # closed-loop seeds: no trainer sees them (training 0-99, the Critic's held-out set 1000+)


def add_episode_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a closed-loop evaluation."""
    p.add_argument("--scenario", nargs="+", default=["ordered", "scattered", "left_cup", "fallen"])
    p.add_argument("--episodes", type=int, default=20, help="per scenario")
    p.add_argument("--seed-start", type=int, default=EVAL_SEED_START)
    p.add_argument("--mode", default="tri", choices=("tri", "dual", "single"))
    p.add_argument("--time-limit", type=float, default=120.0, help="seconds per episode")
    p.add_argument("--json", required=True)
    p.add_argument("--quiet", action="store_true")


def run_episodes(args: argparse.Namespace, backends: dict[str, tuple[str | None, tuple[str, ...]]],
                 orchestrator_args: tuple[str, ...] = ()) -> dict:
    """Run the episodes ``args`` name with ``backends`` ({service: (backend, options)}) and extra orchestrator
    options; write the report to ``--json``, print its table and return it."""
    from trisystem.evaluation import closed_loop
    from trisystem.launcher import StackConfig, free_ports

    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                         critic_port=critic, robot_id="eval-0",
                         brain_backend=backends["brain"][0] or "oracle", brain_options=backends["brain"][1],
                         cerebellum_backend=backends["cerebellum"][0], cerebellum_options=backends["cerebellum"][1],
                         critic_backend=backends["critic"][0], critic_options=backends["critic"][1],
                         orchestrator_args=orchestrator_args)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    outcomes = closed_loop.run(config, args.scenario, seeds, mode=args.mode, time_limit_s=args.time_limit,
                               progress=not args.quiet)
    doc = closed_loop.report(outcomes, {
        "backends": {"brain": config.brain_backend, "cerebellum": config.cerebellum()[0],
                     "critic": config.critic()[0]},
        "options": {k: list(v[1]) for k, v in backends.items()}, "mode": args.mode, "seeds": seeds,
        "orchestrator_args": list(orchestrator_args), "time_limit_s": args.time_limit, "clock": "wall"})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc["table"], indent=2))
    return doc


def _episodes(args: argparse.Namespace) -> int:
    run_episodes(args, {"brain": (args.brain, tuple(args.brain_option)),
                               "cerebellum": (args.cerebellum, tuple(args.cerebellum_option)),
                               "critic": (args.critic, tuple(args.critic_option))})
    return 0


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``eval`` subcommands to ``parser``."""
    sub = parser.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")
    e = sub.add_parser("episodes", help="closed-loop episodes with the backends named, scored from the twin")
    for service, default in (("brain", "oracle"), ("cerebellum", None), ("critic", None)):
        e.add_argument(f"--{service}", default=default,
                       help=f"{service} backend (default: {default or 'the learned one if committed'})")
        e.add_argument(f"--{service}-option", action="append", default=[], metavar="KEY=VALUE")
    add_episode_arguments(e)
    e.set_defaults(func=_episodes)
