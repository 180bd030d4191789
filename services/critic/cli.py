"""``trisystem critic train | eval | calibrate | export``: the learned Critic's offline commands (the ``critic``
group itself, with ``closed-loop``, is ``trisystem.evaluation.critic``)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def _labels(args: argparse.Namespace):  # noqa: ANN202 - imported lazily, keeps --help free of torch
    from services.critic.learned.labels import LabelConfig

    return LabelConfig(aci_window=args.aci_window)


def _train(args: argparse.Namespace) -> int:
    from services.critic.learned import model as M
    from services.critic.learned.train import TrainArgs, train

    fields = {"weights_dir": args.weights_dir, "view_size": args.view_size}
    recipe = M.get_recipe(args.recipe, **{k: v for k, v in fields.items() if v})
    overrides = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                                   ("frame_stride", args.frame_stride), ("other_stride", args.other_stride),
                                   ("bin_sigma", args.bin_sigma)) if v is not None}
    if overrides:
        recipe = dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, **overrides))
    result = train(TrainArgs(data=[Path(d) for d in args.data], out=Path(args.out), recipe=recipe, seed=args.seed,
                             source=args.source, labels=_labels(args), val_fraction=args.val_fraction,
                             resume=args.resume, threads=args.threads, aci_oversample=args.aci_oversample,
                             progress=not args.quiet,
                             cache_dir=Path(args.cache) if args.cache else None))
    print(json.dumps(result.get("final", {}), indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.critic.learned.evaluate import EvalArgs, evaluate

    json_out = Path(args.json)
    plot = Path(args.plot) if args.plot else json_out.with_suffix(".png")
    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    res = evaluate(EvalArgs(checkpoint=Path(args.checkpoint), data=[Path(d) for d in args.data], json_out=json_out,
                            plot_out=plot, episodes=episodes, latency_calls=args.latency_calls,
                            threads=args.threads, source=args.source, progress=not args.quiet))
    keys = ("episodes", "voc", "value_mae", "aci_onsets", "aci_recall", "false_alarms_per_episode", "no_verdict_rate")
    print(json.dumps({**{k: res[k] for k in keys}, "completion": res["completion"],
                      "latency": res["latency"], "goals": res["goals"]}, indent=2))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from services.critic.learned.calibrate import calibrate

    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    doc = calibrate(Path(args.checkpoint), [Path(d) for d in args.data], episodes, progress=not args.quiet)
    print(json.dumps(doc["subtasks"], indent=2))
    return 0


def _export(args: argparse.Namespace) -> int:
    from services.common.learned import export
    from services.critic.learned.model import EXPORT_FILES

    return export.command(args, EXPORT_FILES, export.florence2_weights)


def _export_arguments(p: argparse.ArgumentParser) -> None:
    from services.common.learned.export import add_arguments

    add_arguments(p)


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add the Critic's offline subcommands (train, eval, calibrate, export) to ``sub``."""

    t = sub.add_parser("train", help="train a Critic on a recorded dataset")
    t.add_argument("--recipe", choices=("tiny", "base"), default="tiny")
    t.add_argument("--data", required=True, nargs="+", help="LeRobot v3.0 dataset directories (trisystem twin "
                   "collect), read as one")
    t.add_argument("--out", required=True, help="checkpoint directory (resumable)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true", help="continue from OUT/train_state.pt")
    t.add_argument("--source", default="gt", help="subtask label source: gt (twin truth) or auto (annotation)")
    t.add_argument("--weights-dir", default="", help="base recipe: local directory with real Florence-2 weights")
    t.add_argument("--view-size", type=int, default=0, help="side of each camera view fed to the model (default: "
                   "the recipe's)")
    t.add_argument("--epochs", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--frame-stride", type=int, help="train on every n-th frame")
    t.add_argument("--other-stride", type=int, help="also ask every n-th labeled frame about a subtask that is not "
                   "running there (default 0: off)")
    t.add_argument("--aci-window", type=int, default=20, help="final frames of an anomalous segment labeled <aci>")
    t.add_argument("--aci-oversample", type=int, default=4)
    t.add_argument("--bin-sigma", type=float, help="soft bin targets, in bins (0 = plain cross-entropy)")
    t.add_argument("--val-fraction", type=float, default=0.15)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--cache", default="", help="frame cache directory (default OUT/cache)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)

    e = sub.add_parser("eval", help="evaluate a checkpoint on held-out episodes")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--data", required=True, nargs="+", help="held-out dataset directories")
    e.add_argument("--json", required=True, help="where to write the figures")
    e.add_argument("--plot", default="", help="PNG of predicted vs true progress (default: next to --json)")
    e.add_argument("--episodes", default="", help="comma-separated episode indices (default all)")
    e.add_argument("--source", default=None, help="label source (default: the checkpoint's)")
    e.add_argument("--latency-calls", type=int, default=200)
    e.add_argument("--threads", type=int, default=1)
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_eval)

    c = sub.add_parser("calibrate", help="pick tau_succ and propose N_stag per subtask from validation episodes")
    c.add_argument("--checkpoint", required=True)
    c.add_argument("--data", required=True, nargs="+", help="dataset directories holding validation episodes")
    c.add_argument("--episodes", default="", help="comma-separated episode indices (default: the validation split)")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=_calibrate)

    x = sub.add_parser("export", help="copy a trained checkpoint for shipping (half-precision weights, no state)")
    _export_arguments(x)
    x.set_defaults(func=_export)
