"""``trisystem eval table1``: the paper's Table 1 on the twin, beside the paper's numbers; ``run_grid``, which
``eval table2`` shares.

Modes (single, dual, tri) x scenarios x trials, on held-out seeds from ``EVAL_SEED_START`` (no trainer saw them),
the same seeds for every mode. Every row runs through ``run_episodes`` (its episodes side by side on ``--robots``
twin agents; rows with the same backends on one stack), so each episode ends the same way in every mode: at the
system's claim, ``--end-after-success`` seconds after the twin shows the task done, or at the time limit. The
backends are the learned ones where their checkpoints exist (``learned_backends`` says what runs instead, and why,
when one is missing); ``--backends oracle`` gives the upper-bound rows. Outputs: ``<out>/table1.json``,
``table1.md`` (ours beside the paper's), ``table1.png`` (bars with Wilson 95 % intervals); each episode's run folder
stays in ``--runs``, from which an interrupted evaluation resumes.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path
from typing import Any

from trisystem.evaluation.runner import add_episode_arguments, clock_settings, run_episodes, stack_config
from trisystem.launcher import LEARNED_BRAIN, LEARNED_CEREBELLUM, LEARNED_CRITIC, REPO, Stack, control_token, home_dir

MODES = ("single", "dual", "tri")
SCENARIOS = ("ordered", "scattered", "left_cup", "fallen")
SINGLE_CEREBELLUM = REPO / "models" / "cerebellum" / "single"  # trained on the instruction only (the Single baseline)
# Table 1 of the paper (Arrange the Tableware, pi0.5, successes of 10 real-world trials).
PAPER_TABLE1 = {"single": {"ordered": 8, "scattered": 0, "left_cup": 0, "fallen": 2},
                "dual": {"ordered": 7, "scattered": 6, "left_cup": 1, "fallen": 5},
                "tri": {"ordered": 10, "scattered": 9, "left_cup": 7, "fallen": 7}}
PAPER_TRIALS = 10

Backends = dict[str, tuple[str, tuple[str, ...]]]


def oracle_backends(mode: str) -> tuple[Backends, list[str]]:
    """The upper bound: the oracle Brain and Critic and the scripted Cerebellum, which read the twin's truth."""
    return {"brain": ("oracle", ()), "cerebellum": ("scripted", ()), "critic": ("oracle", ())}, []


def learned_backends(mode: str) -> tuple[Backends, list[str]]:
    """The learned backends of ``mode`` where their checkpoints exist, and a note for each one that runs in place of
    a missing checkpoint."""
    notes = []
    if LEARNED_BRAIN.is_dir():
        brain: tuple[str, tuple[str, ...]] = ("florence2", (f"checkpoint={LEARNED_BRAIN}",))
    else:
        brain = ("oracle", ())
        if mode != "single":
            notes.append(f"{mode}: no learned Brain at {LEARNED_BRAIN}: the oracle Brain (an upper bound) runs")
    if LEARNED_CRITIC.is_dir():
        critic: tuple[str, tuple[str, ...]] = ("florence2", (f"checkpoint={LEARNED_CRITIC}",))
    else:
        critic = ("oracle", ())
        if mode == "tri":
            notes.append(f"tri: no learned Critic at {LEARNED_CRITIC}: the oracle Critic (an upper bound) runs")
    policy = SINGLE_CEREBELLUM if mode == "single" and SINGLE_CEREBELLUM.is_dir() else LEARNED_CEREBELLUM
    if policy.is_dir():
        cerebellum: tuple[str, tuple[str, ...]] = ("flow", (f"checkpoint={policy}",))
        if mode == "single" and policy != SINGLE_CEREBELLUM:
            notes.append(f"single: no instruction-trained policy at {SINGLE_CEREBELLUM}: the subtask policy "
                         f"{policy} gets the instruction")
    else:
        cerebellum = ("scripted", ())
        notes.append(f"{mode}: no learned Cerebellum at {LEARNED_CEREBELLUM}: the scripted expert (an upper bound) "
                     "runs")
    return {"brain": brain, "cerebellum": cerebellum, "critic": critic}, notes


def _same_backends(rows: dict[str, tuple[str, Backends]]) -> list[list[str]]:
    """The rows grouped by identical backends, in order."""
    groups: dict[str, list[str]] = {}
    for row, (_, backends) in rows.items():
        groups.setdefault(repr(sorted(backends.items())), []).append(row)
    return list(groups.values())


def run_grid(args: argparse.Namespace, name: str, rows: dict[str, tuple[str, Backends]], notes: list[str],
             header: dict[str, Any]) -> dict[str, Any]:
    """Every row (its mode and backends) x ``args.scenario`` x ``args.trials``; rows with the same backends share one
    stack. Writes ``<args.out>/<name>.json|md|png`` (``header``: the title, labels and the paper's numbers) and
    returns the JSON document."""
    from trisystem.evaluation.table_report import write_outputs

    for line in notes:
        print(f"eval {name}: {line}", flush=True)
    runs = Path(args.runs) if args.runs else home_dir() / "runs" / f"{name}-{args.backends}"
    started = time.monotonic()
    docs: dict[str, dict[str, Any]] = {}
    for group in _same_backends(rows):
        config = stack_config(args, rows[group[0]][1])
        with Stack(config, control_token(config.home)) as stack:
            stack.start()
            stack.wait_ready()
            for row in group:
                ns = copy.copy(args)
                ns.mode, ns.episodes = rows[row][0], args.trials
                ns.runs, ns.json = str(runs / row), str(runs / f"{row}.json")
                docs[row] = run_episodes(ns, rows[row][1], stack=stack)
    wall = [e["measures"].get("wall_s") or 0.0 for row in rows for e in docs[row]["episodes"]]
    result = {**header, "backends_kind": args.backends, "notes": notes, "trials": args.trials,
              "seeds": list(range(args.seed_start, args.seed_start + args.trials)), **clock_settings(args),
              "rows": {row: {"mode": rows[row][0], "backends": docs[row]["backends"], "options": docs[row]["options"]}
                       for row in rows},
              "cells": {row: docs[row]["table"] for row in rows},
              "evaluation_wall_s": round(time.monotonic() - started, 1), "episodes_wall_s": round(sum(wall), 1),
              "runs": str(runs), "episodes": [e for row in rows for e in docs[row]["episodes"]]}
    write_outputs(result, Path(args.out), name)
    print(f"eval {name}: {Path(args.out) / (name + '.md')} ({result['evaluation_wall_s']:.0f} s)")
    return result


def _table1(args: argparse.Namespace) -> int:
    unknown = sorted(set(args.scenario) - set(SCENARIOS))
    if unknown or args.trials < 1:
        raise SystemExit(f"eval table1: scenarios must be among {SCENARIOS} (got {unknown}) and --trials >= 1")
    choose = oracle_backends if args.backends == "oracle" else learned_backends
    rows: dict[str, tuple[str, Backends]] = {}
    notes: list[str] = []
    for mode in args.modes:
        backends, why = choose(mode)
        rows[mode] = (mode, backends)
        notes += why
    run_grid(args, "table1", rows, notes, {"title": "Table 1", "labels": {},
                                           "paper": {"trials": PAPER_TRIALS, "successes": PAPER_TABLE1}})
    return 0


def register_table1(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``eval table1`` command."""
    t = sub.add_parser("table1", help="the paper's Table 1: modes x scenarios x trials, beside the paper's numbers")
    t.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    t.add_argument("--scenario", nargs="+", default=list(SCENARIOS), help="scenarios (default all four)")
    t.add_argument("--trials", type=int, default=20, help="episodes per mode and scenario")
    t.add_argument("--backends", default="learned", choices=("learned", "oracle"),
                   help="learned (default; what is missing runs its upper bound, with a note) or oracle")
    t.add_argument("--out", default="results", help="where table1.json, table1.md and table1.png go")
    add_episode_arguments(t, scenarios=False)
    t.set_defaults(func=_table1, time_limit=200.0)
