"""``trisystem eval episodes | table1 | table2 | chaos | soak | load``: closed-loop episodes through the stack with
any backends, scored from the twin's trace records (``closed_loop``, run by ``runner``); the paper's Table 1
(``tables``) and its Left-cup ablation (``table2``); through ``trisystem up``: faults injected (``chaos``), many
episodes in a row (``soak``), several robots at once (``load``). The learned models' own ``eval`` commands are
presets of ``eval episodes``."""

from __future__ import annotations

import argparse

from trisystem.evaluation.chaos import register_chaos
from trisystem.evaluation.load import register_load
from trisystem.evaluation.runner import add_episode_arguments, run_episodes
from trisystem.evaluation.soak import register_soak
from trisystem.evaluation.table2 import register_table2
from trisystem.evaluation.tables import register_table1


def _episodes(args: argparse.Namespace) -> int:
    run_episodes(args, {"brain": (args.brain, tuple(args.brain_option)),
                        "cerebellum": (args.cerebellum, tuple(args.cerebellum_option)),
                        "critic": (args.critic, tuple(args.critic_option))})
    return 0


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``eval`` subcommands to ``parser``."""
    sub = parser.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")
    e = sub.add_parser("episodes", help="closed-loop episodes with the backends named, scored from the twin")
    for service, default in (("brain", None), ("cerebellum", None), ("critic", None)):
        e.add_argument(f"--{service}", default=default,
                       help=f"{service} backend (default: {default or 'the learned one if committed'})")
        e.add_argument(f"--{service}-option", action="append", default=[], metavar="KEY=VALUE")
    add_episode_arguments(e)
    e.set_defaults(func=_episodes)
    register_table1(sub)
    register_table2(sub)
    register_chaos(sub)
    register_soak(sub)
    register_load(sub)
