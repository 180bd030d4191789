"""``trisystem critic ...``: the learned Critic's commands (``services.critic.cli``: train, eval, calibrate, export)
and ``closed-loop``, which runs the stack with the learned Critic, the scripted Cerebellum and the oracle Brain
(so that the Critic alone is measured) and audits every trigger against the twin's account (``triggers``)."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from trisystem.evaluation.runner import add_episode_arguments
from trisystem.intervals import wilson


def _closed_loop(args: argparse.Namespace) -> int:
    from trisystem.evaluation.runner import run_episodes
    from trisystem.evaluation.triggers import audit, plot

    options = (f"checkpoint={Path(args.checkpoint).resolve()}",) if args.checkpoint else ()
    backends = {"brain": ("oracle", ()), "cerebellum": ("scripted", ()), "critic": ("florence2", options)}
    doc = run_episodes(args, backends, orchestrator_args=tuple(shlex.split(args.orchestrator)))
    rows = []
    for ep in doc["episodes"]:
        a = audit(Path(ep["run_dir"]), ep["required"])
        rows.append({"scenario": ep["scenario"], "seed": ep["seed"], "success": ep["success"],
                     "brain_calls": sum(ep["brain_calls"].values()), "audit": a})
    n = len(rows)
    within = sum(r["brain_calls"] <= 1.5 * r["audit"]["brain_call_minimum"] for r in rows)
    clean = sum(not r["audit"]["false_completions"] and not r["audit"]["false_aci"] for r in rows)
    doc["critic"] = {
        "false_completions_per_episode": sum(r["audit"]["false_completions"] for r in rows) / n,
        "false_aci_per_episode": sum(r["audit"]["false_aci"] for r in rows) / n,
        "episodes_without_a_false_trigger": clean, "episodes_without_a_false_trigger_ci95": wilson(clean, n),
        "brain_calls_within_1.5x_minimum": within, "brain_calls_within_1.5x_minimum_ci95": wilson(within, n),
        "per_episode": [{k: v for k, v in r.items() if k != "audit"} | {
            k: r["audit"][k] for k in ("false_completions", "false_aci", "brain_call_minimum", "triggers")}
            for r in rows]}
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    plot_path = Path(args.plot) if args.plot else Path(args.json).with_suffix(".png")
    plot(rows, plot_path)
    print(json.dumps({k: v for k, v in doc["critic"].items() if k != "per_episode"}, indent=2))
    print(f"per-episode timelines: {plot_path}")
    return 0


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """The Critic's offline commands, and ``closed-loop``."""
    from services.critic.cli import add_commands

    sub = parser.add_subparsers(dest="critic_command", metavar="SUBCOMMAND")
    add_commands(sub)
    c = sub.add_parser("closed-loop", help="the learned Critic in the stack (scripted Cerebellum, oracle Brain), "
                                           "every trigger audited against the twin")
    c.add_argument("--checkpoint", default="", help="default: models/critic/tiny")
    c.add_argument("--orchestrator", default="", help='extra orchestrator options, e.g. "--rearm-ticks 0"')
    c.add_argument("--plot", default="", help="per-episode V_t timelines (default: next to --json)")
    add_episode_arguments(c)
    c.set_defaults(func=_closed_loop)
