"""``trisystem brain train | eval | export``: the learned Brain's offline commands."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def _train(args: argparse.Namespace) -> int:
    from services.brain.learned import model as M
    from services.brain.learned.train import TrainArgs, train

    views: dict[str, object] = {"view_size": args.view_size} if args.view_size else {}
    if args.crop:
        views["crops"] = {**M.get_recipe(args.recipe).crops, **dict(args.crop)}
    recipe = M.get_recipe(args.recipe, **views)
    over = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                              ("source", args.source), ("window", args.window),
                              ("rare_boost", args.rare_boost), ("alarms_per_segment", args.alarms_per_segment),
                              ("lead_stride", args.lead_stride)) if v is not None}
    if args.arm_explicit:
        over["arm_explicit"] = True
    recipe = dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, **over))
    result = train(TrainArgs(data=[Path(d) for d in args.data], out=Path(args.out), recipe=recipe, seed=args.seed,
                             val_fraction=args.val_fraction, resume=args.resume, threads=args.threads,
                             cache_dir=Path(args.cache) if args.cache else None, progress=not args.quiet))
    print(json.dumps(result.get("final", {}), indent=2))
    return 0


def _crop(text: str) -> tuple[str, tuple[float, float, float, float]]:
    from trisystem.views import parse_crop

    try:
        return parse_crop(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _eval(args: argparse.Namespace) -> int:
    from services.brain.learned.decoding import DecodeConfig
    from services.brain.learned.evaluate import EvalArgs, evaluate

    out = Path(args.json)
    res = evaluate(EvalArgs(checkpoint=Path(args.checkpoint), data=[Path(d) for d in args.data], json_out=out,
                            plot_out=Path(args.plot) if args.plot else out.with_suffix(".png"), source=args.source,
                            latency_calls=args.latency_calls, decode=DecodeConfig(min_prob=args.min_prob),
                            progress=not args.quiet))
    print(json.dumps({k: res[k] for k in ("samples", "accuracy", "accuracy_ci95", "no_plan_rate", "by_kind",
                                          "latency", "goals")}, indent=2))
    print("confusion (rows: true next subtask, columns: predicted):")
    for true, row in res["confusion"].items():
        print(f"  {true[:40]:<40} " + " ".join(f"{n:>5}" for n in row.values()))
    return 0


def _export(args: argparse.Namespace) -> int:
    from services.brain.learned.model import META_FILE
    from services.common.learned import export

    return export.command(args, (META_FILE, "metrics.json"), export.florence2_weights)


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``brain`` subcommands to ``parser``."""
    from services.common.learned.export import add_arguments

    sub = parser.add_subparsers(dest="brain_command", metavar="SUBCOMMAND")
    t = sub.add_parser("train", help="train a Brain on annotated datasets")
    t.add_argument("--recipe", default="tiny")
    t.add_argument("--data", required=True, nargs="+")
    t.add_argument("--out", required=True)
    t.add_argument("--source", choices=("auto", "gt"), help="subtask labels (default auto)")
    t.add_argument("--arm-explicit", action="store_true", help="answers in the arm-explicit phrasing (Table 2)")
    t.add_argument("--view-size", type=int, default=0)
    t.add_argument("--crop", action="append", default=[], type=_crop, metavar="CAMERA=TOP,BOTTOM,LEFT,RIGHT",
                   help="keep this fractional box of a camera before resizing (replaces the recipe's for it)")
    t.add_argument("--window", type=int, help="frames on each side of a decision moment")
    t.add_argument("--rare-boost", type=int,
                   help="repeat rare (moment kind, answer) groups towards the median group, at most this often")
    t.add_argument("--alarms-per-segment", type=int,
                   help='"accident happened" samples inside each clean segment, answered by it (a false <aci>)')
    t.add_argument("--lead-stride", type=int,
                   help="every n-th frame from the twin's end of an accident to the labels' switch (0: none)")
    t.add_argument("--epochs", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--val-fraction", type=float, default=0.1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--cache", default="")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)

    e = sub.add_parser("eval", help="next-subtask accuracy on held-out episodes, confusion matrix, latency")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--data", required=True, nargs="+")
    e.add_argument("--json", required=True)
    e.add_argument("--plot", default="", help="confusion-matrix PNG (default: next to --json)")
    e.add_argument("--source", choices=("auto", "gt"), default=None)
    e.add_argument("--min-prob", type=float, default=0.5)
    e.add_argument("--latency-calls", type=int, default=100)
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_eval)

    x = sub.add_parser("export", help="copy a trained checkpoint for shipping (half-precision weights, no state)")
    add_arguments(x)
    x.set_defaults(func=_export)
