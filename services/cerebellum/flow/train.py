"""Training the flow policy on recorded demonstrations, on the toolkit's loop (validation every epoch, resume,
``metrics.json``). Writes the checkpoint (``model.safetensors``, ``flow.json`` with the config, the normalizer,
the prompts and the split) and the loop's ``train_state.pt`` to ``out``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from services.cerebellum.flow import policy as P
from services.cerebellum.flow.config import FlowConfig
from services.cerebellum.flow.data import Samples, build_samples
from services.cerebellum.flow.model import FlowPolicy
from services.cerebellum.flow.processor import Normalizer, TextTable, relative_mask
from services.common.learned.tiles import augment, random_shift
from services.common.learned.training import Loop, RunArgs, split_episodes, validation_rows, will_resume
from trisystem.dataset.columns import ENVIRONMENT_KEY
from trisystem.dataset.reader import DatasetUnion, open_dataset

VAL_STRIDE = 10  # validation frames: every 10th kept frame of the held-out episodes
POSE_STD_FLOOR = 0.01  # 1 cm, and a hundredth of uprightness: an object that never moves is not scaled up


@dataclass(kw_only=True)
class TrainArgs(RunArgs):
    """One flow-policy training run."""

    config: FlowConfig
    max_val: int = 512


def chunk_errors(policy: P.Policy, s: Samples, rows: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Sampled chunks against the demonstrated ones on ``rows``: mean absolute joint error (rad; grippers in
    their normalized opening) at the first step and over the chunk, the mean change from one step of a sampled
    chunk to the next (the demonstrations' own is ``demo_step_change``: what is above it is jitter), the flow
    loss, and the two errors per prompt (``by_prompt``: a subtask the policy cannot do shows here first)."""
    errs_first, errs_all, changes, demo_changes, losses = [], [], [], [], []
    g = torch.Generator().manual_seed(seed)
    chunk = policy.config.horizon * policy.config.action_dim
    for start in range(0, len(rows), 128):
        r = rows[start:start + 128]
        noise = torch.randn((len(r), chunk), generator=g)
        pred = policy.predict(np.asarray(s.tiles[r]), s.state[r], [s.prompt[i] for i in r], noise)
        err = np.abs(pred - s.chunk[r])
        errs_first.append(err[:, 0].mean(1))
        errs_all.append(err.mean((1, 2)))
        changes.append(np.abs(np.diff(pred, axis=1)).mean((1, 2)))
        demo_changes.append(np.abs(np.diff(s.chunk[r], axis=1)).mean((1, 2)))
        with torch.no_grad():
            cond = policy.net.condition(policy.net.features(torch.from_numpy(np.asarray(s.tiles[r]))),
                                        torch.from_numpy(policy.normalizer.state(s.state[r])),
                                        policy.texts([s.prompt[i] for i in r]))
            target = torch.from_numpy(policy.normalizer.target(s.chunk[r], s.state[r]))
            losses.append(float(policy.net.loss(cond, target, g)) * len(r))
    first, whole = np.concatenate(errs_first), np.concatenate(errs_all)
    prompts = np.array([s.prompt[i] for i in rows])
    by_prompt = {p: {"samples": int((prompts == p).sum()), "first_step_mae": float(first[prompts == p].mean()),
                     "chunk_mae": float(whole[prompts == p].mean())} for p in sorted(set(prompts))}
    return {"first_step_mae": float(first.mean()), "chunk_mae": float(whole.mean()),
            "step_change": float(np.concatenate(changes).mean()),
            "demo_step_change": float(np.concatenate(demo_changes).mean()),
            "flow_loss": float(sum(losses) / len(rows)), "by_prompt": by_prompt}


@dataclass(frozen=True)
class PoseScale:
    """The pose head's normalization: the training poses' mean and std (floored), and their names."""

    mean: np.ndarray
    std: np.ndarray
    names: tuple[str, ...]

    @staticmethod
    def fit(poses: np.ndarray, names: tuple[str, ...]) -> PoseScale:
        return PoseScale(poses.mean(0), np.maximum(poses.std(0), POSE_STD_FLOOR), names)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        return ((poses - self.mean) / self.std).astype(np.float32)


def pose_errors(policy: P.Policy, s: Samples, rows: np.ndarray, scale: PoseScale) -> dict[str, Any]:
    """How far the pose head puts each object from where it is, on ``rows``: the mean distance (cm) by object
    and over all of them. What the views' keypoints say of the objects' positions."""
    assert s.poses is not None and policy.net.poses is not None
    with torch.no_grad():
        out = torch.cat([policy.net.pose(policy.net.features(torch.from_numpy(np.asarray(s.tiles[r]))),
                                         torch.from_numpy(policy.normalizer.state(s.state[r])))
                         for r in np.array_split(rows, max(1, len(rows) // 128))]).numpy()
    pred = out * scale.std + scale.mean
    objects = sorted({n.rsplit(".", 1)[0] for n in scale.names})
    by_object = {}
    for o in objects:
        axes = [scale.names.index(f"{o}.{k}") for k in ("x", "y", "z") if f"{o}.{k}" in scale.names]
        by_object[o] = float(100 * np.linalg.norm(pred[:, axes] - s.poses[rows][:, axes], axis=1).mean())
    return {"pose_error_cm": float(np.mean(list(by_object.values()))), "pose_error_cm_by_object": by_object}


def _pose_names(ds: DatasetUnion) -> tuple[str, ...]:
    names = {tuple(p.info["features"].get(ENVIRONMENT_KEY, {}).get("names", ())) for p in ds.parts}
    if len(names) != 1:
        raise ValueError(f"the datasets disagree on {ENVIRONMENT_KEY}: {sorted(names)}")
    return names.pop()


def train(args: TrainArgs) -> dict[str, Any]:
    """Train (or resume) a flow policy; returns the final metrics (also written to ``out/metrics.json``)."""
    args.seed_everything()
    cfg, out = args.config, args.out
    ds = open_dataset(args.data)
    train_eps, val_eps = split_episodes(ds.num_episodes, args.val_fraction, args.seed)
    tr = build_samples(ds, train_eps, cfg, args.cache, args.progress)
    va = build_samples(ds, val_eps, cfg, args.cache, args.progress, stride=VAL_STRIDE) if val_eps else None
    scale: PoseScale | None = None
    if tr.poses is not None:
        scale = PoseScale.fit(tr.poses, _pose_names(ds))
        cfg = dataclasses.replace(cfg, pose_dim=tr.poses.shape[1])
    if will_resume(out, args.resume):
        policy = P.load(out)
    else:
        norm = Normalizer.fit(tr.state, tr.chunk, relative_mask(cfg.action_dim, cfg.relative_arms))
        policy = P.Policy(cfg, FlowPolicy(cfg), norm, TextTable(sorted(set(tr.prompt))))
    net, norm = policy.net, policy.normalizer
    targets = torch.from_numpy(norm.target(tr.chunk, tr.state))
    states = torch.from_numpy(norm.state(tr.state))
    prompts = policy.texts(tr.prompt)
    val_rows = validation_rows(len(va), args.max_val, args.seed) if va is not None else None

    poses = torch.from_numpy(scale(tr.poses)) if scale is not None else None

    def batch_loss(rows: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        tiles = np.asarray(tr.tiles[rows])
        if cfg.train.augment:
            tiles = augment(random_shift(tiles, cfg.views.view_size, cfg.train.shift, rng), rng)
        features = net.features(torch.from_numpy(tiles))
        loss = net.loss(net.condition(features, states[rows], prompts[rows]), targets[rows])
        if poses is not None:
            loss = loss + cfg.train.pose_loss * nn.functional.mse_loss(net.pose(features, states[rows]), poses[rows])
        return loss

    def validate() -> dict[str, Any]:
        assert va is not None and val_rows is not None
        errors = chunk_errors(policy, va, val_rows, args.seed)
        if scale is not None:
            errors |= pose_errors(policy, va, val_rows, scale)
        return errors

    meta = {"seed": args.seed, "data": [str(d) for d in args.data], "train_episodes": train_eps,
            "val_episodes": val_eps}

    def metrics(history: list[dict[str, Any]]) -> dict[str, Any]:
        return {"recipe": cfg.name, "parameters": policy.num_parameters(), "seed": args.seed,
                "train_samples": len(tr), "val_samples": len(va) if va is not None else 0,
                "train_samples_by_prompt": {p: tr.prompt.count(p) for p in sorted(set(tr.prompt))},
                "phrasing": cfg.train.phrasing, "source": cfg.train.source,
                "left_arm_bowls": cfg.train.left_arm_bowls, "pose_loss": cfg.train.pose_loss,
                "prompts": policy.texts.texts, "epochs": history,
                "final": history[-1] if history else {}}

    loop = Loop(out=out, optim=cfg.train, module=net, params=list(net.parameters()),
                epoch_rows=np.arange(len(tr)), batch_loss=batch_loss,
                save=lambda done: policy.save(out, {**meta, "epochs_done": done}), metrics=metrics,
                validate=validate if va is not None and val_rows is not None else None,
                seed=args.seed, resume=args.resume, progress=args.progress)
    return loop.run()
