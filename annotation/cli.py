"""``trisystem annotate``: train the retrieval model, annotate a recorded dataset, measure against twin truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from trisystem import vocabulary

DEFAULT_MODEL = Path("models/annotation/retrieval")


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Subcommands of ``trisystem annotate``."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    run = sub.add_parser("run", help="annotate a dataset and write subtask_auto columns")
    ev = sub.add_parser("eval", help="measure both stages against the twin's ground-truth labels")
    for p in (run, ev):
        p.add_argument("--data", type=Path, required=True, help="a recorded LeRobot v3.0 dataset")
        p.add_argument("--backend", choices=("dual-encoder", "transformers"), default="dual-encoder")
        p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="checkpoint or transformers model dir")
        p.add_argument("--plots", type=Path, help="write a Fig.-3-style PNG per episode here")
        p.add_argument("--epsilon", type=float, help="RDP threshold (m); default from KeyframeConfig")
        p.add_argument("--min-gap", type=int, help="minimum frames between keyframes (default 30)")
    ev.add_argument("--json", type=Path, required=True, help="where to write the figures")
    ev.add_argument("--tolerance", type=int, default=15, help="boundary tolerance in frames")
    tr = sub.add_parser("train", help="train the twin retrieval model on ground-truth labelled episodes")
    tr.add_argument("--data", type=Path, required=True, action="append", help="a dataset (repeat for several)")
    tr.add_argument("--out", type=Path, default=DEFAULT_MODEL)
    tr.add_argument("--epochs", type=int, default=8)
    tr.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=_main)


def _texts() -> list[str]:
    return [s.text for s in vocabulary.load().subtasks]


def _base(label: str) -> str:
    return vocabulary.load().base_of(label).text if label and label != vocabulary.load().terminal else ""


def _backend(args: argparse.Namespace):
    if args.backend == "transformers":
        from annotation.retrieval import TransformersRetrieval

        return TransformersRetrieval(args.model)
    from annotation.dual_encoder import DualEncoderRetrieval

    return DualEncoderRetrieval(args.model)


def _config(args: argparse.Namespace):
    from dataclasses import replace

    from annotation.pipeline import PipelineConfig

    cfg = PipelineConfig()
    kf = cfg.keyframes
    if args.epsilon is not None:
        kf = replace(kf, epsilon=args.epsilon)
    if args.min_gap is not None:
        kf = replace(kf, min_gap=args.min_gap)
    return replace(cfg, keyframes=kf)


def _train(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from annotation.dual_encoder import DualEncoderConfig, preprocess, train
    from annotation.pipeline import video_sampler
    from trisystem.dataset.reader import LeRobotDataset

    torch.set_num_threads(1)
    config = DualEncoderConfig(epochs=args.epochs, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    episodes = [(d, e) for d in map(LeRobotDataset, args.data) for e in d]
    images, labels, groups = [], [], []
    for k, (ds, ep) in enumerate(tqdm(episodes, desc="decoding episodes", unit="ep")):
        truth = [_base(x) for x in ep.subtask()]
        frames = [t for t, x in enumerate(truth) if x]
        pick = sorted(rng.choice(frames, size=min(config.frames_per_episode, len(frames)), replace=False).tolist())
        frames_at = video_sampler(ep, ds.cameras)
        # tiled right away: the full-size frames of tens of thousands of samples would not fit in memory
        images += [preprocess(v, config) for v in frames_at(pick)]
        labels += [truth[t] for t in pick]
        groups += [k] * len(pick)
    metrics = train(torch.stack(images), labels, _texts(), args.out, config, groups=groups)
    print(json.dumps(metrics, indent=2))
    return 0


def _annotate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from annotation.evaluate import score_episode, summarize
    from annotation.kinematics import ee_paths, grippers
    from annotation.pipeline import annotate_states, video_sampler
    from annotation.plot import plot_episode
    from trisystem.dataset.reader import LeRobotDataset
    from trisystem.dataset.writeback import write_subtask_labels

    ds = LeRobotDataset(args.data)
    backend, config, texts = _backend(args), _config(args), _texts()
    results, scores = {}, []
    for ep in tqdm(ds, total=len(ds), desc="annotating"):
        ann = annotate_states(ep.state, video_sampler(ep, ds.cameras), backend, texts, config)
        results[ep.index] = ann.frame_labels
        truth = [_base(x) for x in ep.subtask()]
        if args.action == "eval":
            noisy = bool(np.any(ep.fault != ""))
            scores.append(score_episode(ep.index, ann, truth, noisy, args.tolerance))
        if args.plots:
            plot_episode(args.plots / f"episode_{ep.index:04d}.png", ee_paths(ep.state), grippers(ep.state), ann, truth,
                         title=f"episode {ep.index}")
    if args.action == "run":
        cols = write_subtask_labels(args.data, "auto", results)
        print(f"wrote {cols} for {len(results)} episodes in {args.data}")
        return 0
    summary = summarize(scores)
    for group, figures in summary.items():
        print(f"[{group}] " + ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in figures.items()))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"summary": summary, "episodes": [s.__dict__ for s in scores]}, indent=2) + "\n")
    return 0


def _main(args: argparse.Namespace) -> int:
    return _train(args) if args.action == "train" else _annotate(args)
