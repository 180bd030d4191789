"""``trisystem cerebellum train | eval | export``: the learned Cerebellum's commands.

``train`` fits a flow policy on recorded datasets (``services.cerebellum.flow``) and plots its predicted against
the demonstrated trajectories of held-out episodes; ``eval`` runs closed-loop episodes through the stack with the
policy as System One and the oracle Brain and Critic (or the learned Critic), so that System One is what is
measured; ``export`` ships a checkpoint. ``eval`` starts the whole stack, which is why this group is in the roof.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from trisystem.evaluation.runner import add_episode_arguments, add_model_arguments, model_options


def _train(args: argparse.Namespace) -> int:
    from services.cerebellum.flow.config import get_config
    from services.cerebellum.flow.plot import plot_trajectories
    from services.cerebellum.flow.policy import load
    from services.cerebellum.flow.train import TrainArgs, train
    from trisystem.dataset.reader import open_dataset

    cfg = get_config(args.recipe)
    top = {k: v for k, v in (("horizon", args.horizon), ("steps", args.steps), ("predict", args.predict),
                             ("keypoints", args.keypoints)) if v is not None}
    if args.pose_condition:
        top["pose_condition"] = True
    if args.absolute_arms:
        top["relative_arms"] = False
    if args.view_size:
        top["views"] = dataclasses.replace(cfg.views, view_size=args.view_size)
    train_over = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                                    ("frame_stride", args.frame_stride), ("source", args.source),
                                    ("phrasing", args.phrasing), ("shift", args.shift), ("ema", args.ema),
                                    ("pose_loss", args.pose_loss))
                  if v is not None}
    if args.no_left_arm_bowls:
        train_over["left_arm_bowls"] = False
    cfg = dataclasses.replace(cfg, **top, train=dataclasses.replace(cfg.train, **train_over))
    out = Path(args.out)
    result = train(TrainArgs(data=[Path(d) for d in args.data], out=out, config=cfg, seed=args.seed,
                             val_fraction=args.val_fraction, resume=args.resume, threads=args.threads,
                             cache_dir=Path(args.cache) if args.cache else None, progress=not args.quiet))
    meta = json.loads((out / "flow.json").read_text())
    if meta["val_episodes"]:
        plot_trajectories(load(out), open_dataset(meta["data"]), meta["val_episodes"][:3], out / "trajectories.png")
    print(json.dumps(result.get("final", {}), indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from trisystem.evaluation.runner import run_episodes

    run_episodes(args, {"brain": ("oracle", ()), "cerebellum": ("flow", model_options(args)),
                        "critic": (args.critic, ())})
    return 0


def _export(args: argparse.Namespace) -> int:
    import torch

    from services.cerebellum.flow.policy import load
    from services.common.learned import export

    def writer(dtype: torch.dtype) -> export.WeightsWriter:
        def write(src: Path, dst: Path) -> None:
            meta = json.loads((src / "flow.json").read_text())
            keep = {k: v for k, v in meta.items() if k not in ("config", "normalizer", "prompts")}
            load(src).save(dst, keep, dtype)

        return write

    return export.command(args, ("metrics.json", "trajectories.png"), writer)


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``cerebellum`` subcommands to ``parser``."""
    sub = parser.add_subparsers(dest="cerebellum_command", metavar="SUBCOMMAND")
    t = sub.add_parser("train", help="train a flow policy on recorded datasets")
    t.add_argument("--recipe", default="small")
    t.add_argument("--data", required=True, nargs="+", help="LeRobot v3.0 dataset directories, read as one")
    t.add_argument("--out", required=True, help="checkpoint directory (resumable)")
    t.add_argument("--source", choices=("auto", "gt"), help="subtask labels: auto (annotation, default) or gt")
    t.add_argument("--phrasing", choices=("plain", "arm_explicit", "instruction"),
                   help="prompt: the subtask, its arm-explicit phrasing, or the instruction (the Single baseline)")
    t.add_argument("--no-left-arm-bowls", action="store_true", help="leave out bowl attempts of the left arm")
    t.add_argument("--view-size", type=int, default=0)
    t.add_argument("--horizon", type=int)
    t.add_argument("--keypoints", type=int, help="spatial-softmax keypoints per view")
    t.add_argument("--steps", type=int, help="Euler steps K at inference")
    t.add_argument("--predict", choices=("velocity", "chunk"),
                   help="the network's output: the velocity (pi0's) or the clean chunk (default)")
    t.add_argument("--epochs", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--frame-stride", type=int)
    t.add_argument("--shift", type=int, help="random translation of each view by up to this many pixels")
    t.add_argument("--ema", type=float, help="decay of the weights' moving average that is saved (0: none)")
    t.add_argument("--pose-loss", type=float,
                   help="weight of the auxiliary loss that regresses the objects' recorded poses from the views' "
                   "keypoints (a training target only; 0: none)")
    t.add_argument("--pose-condition", action="store_true",
                   help="the condition also reads the pose head's estimate of the objects' poses (needs --pose-loss)")
    t.add_argument("--absolute-arms", action="store_true",
                   help="predict the arms' joint targets absolute, not relative to the state")
    t.add_argument("--val-fraction", type=float, default=0.1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--cache", default="", help="tile cache directory (default OUT/cache)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)

    e = sub.add_parser("eval", help="closed-loop episodes with the policy as System One (oracle Brain)")
    add_model_arguments(e, "models/cerebellum/flow", "noise_scale=0")
    e.add_argument("--critic", default="oracle", help="Critic backend: oracle (default) or florence2")
    add_episode_arguments(e)
    e.set_defaults(func=_eval)

    from trisystem.evaluation import probe

    pr = sub.add_parser("probe", help="a backend on the twin in one process, the twin's truth naming the subtask")
    probe.add_arguments(pr)
    pr.set_defaults(func=probe.command)

    x = sub.add_parser("export", help="copy a trained checkpoint for shipping (half-precision weights, no state)")
    from services.common.learned.export import add_arguments

    add_arguments(x)
    x.set_defaults(func=_export)
