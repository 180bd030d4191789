"""``trisystem critic ...``: the learned Critic's commands (``services.critic.cli``: train, eval, calibrate, export)
and ``closed-loop``, which runs the stack with the learned Critic, the scripted Cerebellum and the oracle Brain
(so that the Critic alone is measured) and audits every trigger against the twin's account (``triggers``)."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path
from typing import Any

from trisystem.evaluation.runner import add_episode_arguments, add_model_arguments, model_options
from trisystem.evaluation.triggers import audit, plot, within_budget
from trisystem.intervals import bootstrap_mean, wilson

PUSH_TICKS = 3  # the goal: the push preempted within 3 control ticks


def _closed_loop(args: argparse.Namespace) -> int:
    from trisystem.evaluation.runner import run_episodes

    backends = {"brain": ("oracle", ()), "cerebellum": ("scripted", ()), "critic": ("florence2", model_options(args))}
    doc = run_episodes(args, backends, orchestrator_args=tuple(shlex.split(args.orchestrator)))
    rows = []
    for ep in doc["episodes"]:
        a = audit(Path(ep["run_dir"]), ep["required"])
        rows.append({"scenario": ep["scenario"], "seed": ep["seed"], "success": ep["success"],
                     "brain_calls": sum(ep["brain_calls"].values()), "audit": a,
                     "flush_after_push_ticks": (ep.get("measures") or {}).get("flush_after_push_ticks")})
    doc["critic"] = critic_figures(rows) | {
        "per_scenario": {sc: critic_figures([r for r in rows if r["scenario"] == sc])
                         for sc in dict.fromkeys(r["scenario"] for r in rows)},
        "per_episode": [{k: v for k, v in r.items() if k != "audit"} | {
            k: r["audit"][k] for k in ("false_completions", "false_aci", "brain_call_minimum", "triggers")}
            for r in rows]}
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    plot_path = Path(args.plot) if args.plot else Path(args.json).with_suffix(".png")
    plot(rows, plot_path)
    print(json.dumps({k: v for k, v in doc["critic"].items() if k not in ("per_episode", "per_scenario")}, indent=2))
    print(f"per-episode timelines: {plot_path}")
    return 0


def critic_figures(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The closed-loop goals of the Critic over audited episodes, each with its 95 % interval: false completions and
    false ``<aci>`` per episode (bootstrap over episodes), episodes with Brain calls within ``BRAIN_CALL_BUDGET``
    times the minimum, and pushes caught within ``PUSH_TICKS`` control ticks (of the episodes whose twin recorded a
    push; Wilson)."""
    n = len(rows)
    fc = [r["audit"]["false_completions"] for r in rows]
    fa = [r["audit"]["false_aci"] for r in rows]
    within = sum(within_budget(r["brain_calls"], r["audit"]["brain_call_minimum"]) for r in rows)
    clean = sum(not c and not a for c, a in zip(fc, fa, strict=True))
    pushed = [r for r in rows if r["audit"]["push_time"] is not None]
    caught = sum(r["flush_after_push_ticks"] is not None and r["flush_after_push_ticks"] <= PUSH_TICKS for r in pushed)
    calls = sum(r["brain_calls"] for r in rows)
    minimum = sum(r["audit"]["brain_call_minimum"] for r in rows)
    return {"episodes": n, "successes": sum(r["success"] for r in rows),
            "false_completions_per_episode": sum(fc) / n if n else None,
            "false_completions_per_episode_ci95": bootstrap_mean(fc),
            "false_aci_per_episode": sum(fa) / n if n else None, "false_aci_per_episode_ci95": bootstrap_mean(fa),
            "episodes_without_a_false_trigger": clean, "episodes_without_a_false_trigger_ci95": wilson(clean, n),
            "brain_calls": calls, "brain_call_minimum": minimum,
            "brain_calls_within_1.5x_minimum": within, "brain_calls_within_1.5x_minimum_ci95": wilson(within, n),
            f"push_caught_within_{PUSH_TICKS}_ticks": caught, "pushes": len(pushed),
            f"push_caught_within_{PUSH_TICKS}_ticks_ci95": wilson(caught, len(pushed))}


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """The Critic's offline commands, and ``closed-loop``."""
    from services.critic.cli import add_commands

    sub = parser.add_subparsers(dest="critic_command", metavar="SUBCOMMAND")
    add_commands(sub)
    c = sub.add_parser("closed-loop", help="the learned Critic in the stack (scripted Cerebellum, oracle Brain), "
                                           "every trigger audited against the twin")
    add_model_arguments(c, "models/critic/tiny", "value=bin")
    c.add_argument("--orchestrator", default="", help='extra orchestrator options, e.g. "--rearm-ticks 0"')
    c.add_argument("--plot", default="", help="per-episode V_t timelines (default: next to --json)")
    add_episode_arguments(c)
    c.set_defaults(func=_closed_loop)
