"""``trisystem eval table2``: the paper's ablation on Left cup (its Table 2), on the twin, in the Tri mode.

| case | prompts | prompt source | left-arm bowl data | Cerebellum | Brain |
|---|---|---|---|---|---|
| 1 | plain | the Brain | without | flow, trained with ``--no-left-arm-bowls`` | learned, plain |
| 2 | plain | the Brain | with | flow (the default checkpoint) | learned, plain |
| 3 | arm-explicit | the Brain | with | flow, trained with ``--phrasing arm_explicit`` | learned, arm-explicit recipe |
| 4 | arm-explicit | ground truth | with | flow, arm-explicit | oracle, ``arm_explicit=true`` |

Each checkpoint's folder is an option (defaults under ``models/``); where one is missing its upper bound runs (the
scripted Cerebellum, the oracle Brain in the case's phrasing) with a note. ``--backends oracle`` runs every case on
the upper bounds. The episodes, outputs and resumption are ``eval table1``'s (``tables.run_grid``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from trisystem.evaluation.runner import add_episode_arguments
from trisystem.evaluation.tables import LEARNED_BRAIN, PAPER_TRIALS, Backends, run_grid
from trisystem.launcher import LEARNED_CEREBELLUM, LEARNED_CRITIC, REPO

MODELS = REPO / "models"
CASES = ("case1", "case2", "case3", "case4")
LABELS = {"case1": "Case 1: plain, S2, no left-arm bowls", "case2": "Case 2: plain, S2, left-arm bowls",
          "case3": "Case 3: arm-explicit, S2, left-arm bowls", "case4": "Case 4: arm-explicit, GT, left-arm bowls"}
# Table 2 of the paper (successes of 10 real-world trials on Left cup).
PAPER_TABLE2 = {"case1": {"left_cup": 0}, "case2": {"left_cup": 7}, "case3": {"left_cup": 3}, "case4": {"left_cup": 9}}


def case_backends(case: str, args: argparse.Namespace) -> tuple[Backends, list[str]]:
    """The backends of one case (module doc) and a note for each checkpoint that is missing."""
    arm = case in ("case3", "case4")
    oracle_brain = ("oracle", ("arm_explicit=true",) if arm else ())
    if args.backends == "oracle":
        return {"brain": oracle_brain, "cerebellum": ("scripted", ()), "critic": ("oracle", ())}, []
    notes = []
    policy = Path({"case1": args.flow_no_left_bowls, "case2": args.flow, "case3": args.flow_arm_explicit,
                   "case4": args.flow_arm_explicit}[case])
    if policy.is_dir():
        cerebellum: tuple[str, tuple[str, ...]] = ("flow", (f"checkpoint={policy}",))
    else:
        cerebellum = ("scripted", ())
        notes.append(f"{case}: no flow checkpoint at {policy}: the scripted expert (an upper bound) runs")
    brain_dir = Path(args.brain_arm_explicit if arm else args.brain)
    if case == "case4":
        brain = oracle_brain
    elif brain_dir.is_dir():
        brain = ("florence2", (f"checkpoint={brain_dir}",))
    else:
        brain = oracle_brain
        notes.append(f"{case}: no learned Brain at {brain_dir}: the oracle Brain (ground truth) runs")
    critic: tuple[str, tuple[str, ...]] = ("florence2", (f"checkpoint={LEARNED_CRITIC}",))
    if not LEARNED_CRITIC.is_dir():
        critic = ("oracle", ())
        notes.append(f"{case}: no learned Critic at {LEARNED_CRITIC}: the oracle Critic runs")
    return {"brain": brain, "cerebellum": cerebellum, "critic": critic}, notes


def _table2(args: argparse.Namespace) -> int:
    if args.trials < 1:
        raise SystemExit("eval table2: --trials must be >= 1")
    rows: dict[str, tuple[str, Backends]] = {}
    notes: list[str] = []
    for case in args.cases:
        backends, why = case_backends(case, args)
        rows[case] = ("tri", backends)
        notes += why
    args.scenario = ["left_cup"]
    run_grid(args, "table2", rows, notes, {"title": "Table 2 (Left cup)", "labels": LABELS,
                                           "paper": {"trials": PAPER_TRIALS, "successes": PAPER_TABLE2}})
    return 0


def register_table2(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``eval table2`` command."""
    t = sub.add_parser("table2", help="the paper's Left-cup ablation: four cases x trials, beside the paper's numbers")
    t.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    t.add_argument("--trials", type=int, default=20, help="episodes per case")
    t.add_argument("--backends", default="learned", choices=("learned", "oracle"),
                   help="learned (default; what is missing runs its upper bound, with a note) or oracle")
    t.add_argument("--flow", default=str(LEARNED_CEREBELLUM), help="case 2: plain prompts, with left-arm bowls")
    t.add_argument("--flow-no-left-bowls", default=str(MODELS / "cerebellum" / "flow-no-left-bowls"),
                   help="case 1: plain prompts, trained with --no-left-arm-bowls")
    t.add_argument("--flow-arm-explicit", default=str(MODELS / "cerebellum" / "flow-arm-explicit"),
                   help="cases 3 and 4: trained with --phrasing arm_explicit")
    t.add_argument("--brain", default=str(LEARNED_BRAIN), help="cases 1 and 2: the learned Brain, plain answers")
    t.add_argument("--brain-arm-explicit", default=str(MODELS / "brain" / "tiny-arm-explicit"),
                   help="case 3: the learned Brain trained to answer arm-explicit subtasks")
    t.add_argument("--out", default="results", help="where table2.json, table2.md and table2.png go")
    add_episode_arguments(t, scenarios=False)
    t.set_defaults(func=_table2, time_limit=200.0)
