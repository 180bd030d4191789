"""Training the Brain: cross-entropy on the answer's tokens, teacher forced, on the toolkit's loop (validation
every epoch: constrained-decoding accuracy by moment kind; resume; ``metrics.json``)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.brain.learned import model as M
from services.brain.learned.data import KINDS, Samples, balanced_rows, build_samples
from services.brain.learned.decoding import plan
from services.common.learned.tiles import augment
from services.common.learned.training import Loop, RunArgs, split_episodes, validation_rows, will_resume
from trisystem import vocabulary
from trisystem.dataset.reader import open_dataset


@dataclass(kw_only=True)
class TrainArgs(RunArgs):
    """One Brain training run."""

    recipe: M.Recipe
    max_val: int = 600


def targets(brain: M.BrainModel, texts: list[str]) -> torch.Tensor:
    """(N, L) answer token ids, right-padded with -100 (ignored by the loss)."""
    ids = [brain.answer_token_ids(t) for t in texts]
    out = torch.full((len(ids), max(len(i) for i in ids)), -100, dtype=torch.long)
    for r, i in enumerate(ids):
        out[r, : len(i)] = torch.tensor(i)
    return out


def accuracy(brain: M.BrainModel, s: Samples, rows: np.ndarray, batch: int = 32) -> dict[str, Any]:
    """Constrained answers against the targets on ``rows``: overall, by moment kind, and how often no plan."""
    instruction = vocabulary.load().instruction
    right: Counter[str] = Counter()
    seen: Counter[str] = Counter()
    none = 0
    for start in range(0, len(rows), batch):
        r = rows[start:start + batch]
        ms = [s.moments[i] for i in r]
        answers = plan(brain, s.tiles[r], [instruction] * len(r), [m.memory for m in ms])
        for m, a in zip(ms, answers, strict=True):
            seen[m.kind] += 1
            right[m.kind] += a.subtask == m.target
            none += a.subtask is None
    total = sum(seen.values())
    return {"accuracy": sum(right.values()) / total, "no_plan_rate": none / total,
            **{f"accuracy_{k}": right[k] / seen[k] for k in KINDS if seen[k]}}


def train(args: TrainArgs) -> dict[str, Any]:
    """Train (or resume) a Brain; returns the final metrics (also written to ``out/metrics.json``)."""
    args.seed_everything()
    cfg, out = args.recipe.train, args.out
    ds = open_dataset(args.data)
    train_eps, val_eps = split_episodes(ds.num_episodes, args.val_fraction, args.seed)
    tr = build_samples(ds, train_eps, cfg, args.recipe, args.cache, args.seed, args.progress)
    va = build_samples(ds, val_eps, cfg, args.recipe, args.cache, args.seed, args.progress) if val_eps else None
    brain = M.load(out) if will_resume(out, args.resume) else M.build(args.recipe, seed=args.seed)
    instruction = vocabulary.load().instruction
    tgt = targets(brain, [m.target for m in tr.moments])
    val_rows = validation_rows(len(va), args.max_val, args.seed) if va is not None else None

    def batch_loss(rows: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        tiles = tr.tiles[rows]
        if cfg.augment:
            tiles = augment(tiles, rng)
        inputs = brain.batch_inputs(tiles, [instruction] * len(rows), [tr.moments[i].memory for i in rows])
        t = tgt[rows]
        width = int((t >= 0).sum(1).max())
        t = t[:, :width]
        dec_in = torch.cat([torch.full((len(rows), 1), brain.decoder_start_id), t[:, :-1].clamp_min(0)], dim=1)
        logits = brain.model(**inputs, decoder_input_ids=dec_in).logits
        return torch.nn.functional.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), t.reshape(-1),
                                                 ignore_index=-100)

    meta = {"seed": args.seed, "data": [str(d) for d in args.data], "train_episodes": train_eps,
            "val_episodes": val_eps, "train_config": dataclasses.asdict(cfg)}
    kinds = Counter(m.kind for m in tr.moments)
    epoch_rows = balanced_rows(tr.moments, cfg.rare_boost)

    def metrics(history: list[dict[str, Any]]) -> dict[str, Any]:
        return {"recipe": args.recipe.name, "parameters": brain.num_parameters(), "seed": args.seed,
                "train_samples": len(tr), "train_samples_by_kind": dict(kinds), "rows_per_epoch": len(epoch_rows),
                "val_samples": len(va) if va is not None else 0, "source": cfg.source,
                "arm_explicit": cfg.arm_explicit, "epochs": history, "final": history[-1] if history else {}}

    loop = Loop(out=out, optim=cfg, module=brain.model, params=brain.trainable_parameters(),
                epoch_rows=epoch_rows, batch_loss=batch_loss,
                save=lambda done: brain.save(out, {**meta, "epochs_done": done}), metrics=metrics,
                validate=(lambda: accuracy(brain, va, val_rows)) if va is not None and val_rows is not None else None,
                seed=args.seed, resume=args.resume, progress=args.progress)
    return loop.run()
