"""Training the Critic: causal-LM cross-entropy on the verdict token (paper §3.3), on the toolkit's loop
(``services.common.learned.training``: validation every epoch, resume, ``metrics.json``).

Writes to ``out``: the checkpoint (``model.safetensors``, ``config.json``, tokenizer, ``critic.json`` with the recipe,
the label config and L_max^g per subtask), ``metrics.json`` (per-epoch history) and the loop's ``train_state.pt``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from services.common.learned.tiles import augment
from services.common.learned.training import Loop, RunArgs, split_episodes, validation_rows, will_resume
from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.decoding import DecodeConfig, predict
from services.critic.learned.labels import LabelConfig
from services.critic.learned.metrics import other_subtask_figures, spearman
from trisystem.dataset.reader import open_dataset
from trisystem.progress import TAU_SUCC


@dataclass(kw_only=True)
class TrainArgs(RunArgs):
    """One Critic training run: the recipe (with overrides), the label source and settings, and its knobs."""

    recipe: M.Recipe
    source: str = "gt"
    labels: LabelConfig = field(default_factory=LabelConfig)
    val_fraction: float = 0.15
    threads: int = 1
    aci_oversample: int = 4  # <aci> frames are rare (20 per accident): repeat them in each epoch
    max_val_frames: int = 800


def loss_fn(critic: M.CriticModel, logits: torch.Tensor, targets: torch.Tensor, bin_sigma: float) -> torch.Tensor:
    """Cross-entropy over the two target positions (verdict, ``</s>``); with ``bin_sigma`` > 0 the bin targets are
    spread over neighbouring bins."""
    logp = torch.log_softmax(logits.float(), dim=-1)
    eos = -logp[:, 1, :].gather(1, targets[:, 1:2]).squeeze(1)
    first = logp[:, 0, :]
    if bin_sigma <= 0:
        tok = -first.gather(1, targets[:, 0:1]).squeeze(1)
        return (tok + eos).mean()
    ids = torch.tensor(critic.verdicts.ids)
    bins = len(ids) - 1
    pos = {int(t): k for k, t in enumerate(ids.tolist())}
    k = torch.tensor([pos[int(t)] for t in targets[:, 0]])
    soft = torch.zeros(len(k), len(ids))
    grid = torch.arange(bins, dtype=torch.float32)
    for r, kk in enumerate(k.tolist()):
        if kk == bins:  # <aci> stays a hard target
            soft[r, bins] = 1.0
        else:
            w = torch.exp(-0.5 * ((grid - kk) / bin_sigma) ** 2)
            soft[r, :bins] = w / w.sum()
    tok = -(soft * first[:, ids]).sum(dim=1)
    return (tok + eos).mean()


def validate(critic: M.CriticModel, fs: D.FrameSet, rows: np.ndarray, batch: int = 64) -> dict[str, float]:
    """Quick validation figures on ``rows`` of a frame set: verdict accuracy, value MAE, per-episode-segment
    Spearman (VOC), <aci> recall and false-<aci> rate (frame level) on the running subtask's questions; on questions
    about a subtask that is not running (``FrameSet.other``), ``metrics.other_subtask_figures`` with the paper's
    tau_succ, as ``other_*``."""
    critic.model.eval()
    preds = []
    for s in range(0, len(rows), batch):
        r = rows[s:s + batch]
        preds.extend(predict(critic, fs.images(r), [fs.subtask[i] for i in r], DecodeConfig()))
    texts = [fs.text[i] for i in rows]
    kinds = [p.verdict.kind for p in preds]
    other = fs.other[rows]
    own = ~other
    correct = np.mean([p.verdict.text == t for p, t, o in zip(preds, texts, own, strict=True) if o])
    is_aci = np.array([t == "<aci>" for t in texts])
    said_aci = np.array([k == "anomaly" for k in kinds])
    pv = np.array([p.verdict.value if p.verdict.value is not None else np.nan for p in preds])
    tv = fs.value[rows]
    prog = np.array([k == "progress" for k in kinds]) & ~is_aci & own
    mae = float(np.nanmean(np.abs(pv[prog] - tv[prog]))) if prog.any() else float("nan")
    vocs = []
    keys = [(fs.episode[i], fs.subtask[i]) for i in rows]
    for key in set(keys):
        m = np.array([k == key for k in keys]) & prog
        if m.sum() >= 5:
            vocs.append(spearman(fs.frame[rows][m], pv[m]))
    figures = {
        "accuracy": float(correct),
        "value_mae": mae,
        "voc": float(np.nanmean(vocs)) if vocs else float("nan"),
        "aci_recall_frames": float(said_aci[is_aci].mean()) if is_aci.any() else float("nan"),
        "aci_false_rate_frames": float(said_aci[own & ~is_aci].mean()) if (own & ~is_aci).any() else float("nan"),
        "no_verdict_rate": float(np.mean([k == "no_verdict" for k in kinds])),
    }
    if other.any():
        asked = other_subtask_figures(tv[other], np.array(kinds, dtype=object)[other], pv[other],
                                      np.full(int(other.sum()), TAU_SUCC))
        figures.update({f"other_{k}": v for k, v in asked.items()})
    return figures


def train(args: TrainArgs) -> dict[str, Any]:
    """Train (or resume) a Critic; returns the final metrics (also written to ``out/metrics.json``)."""
    args.seed_everything()
    out = args.out
    ds = open_dataset(args.data)
    train_eps, val_eps = split_episodes(ds.num_episodes, args.val_fraction, args.seed)
    lmax = D.corpus_lmax(ds, train_eps, args.source, args.labels)
    segs = D.episode_segments(ds, args.source, args.labels)
    labels = D.label_episodes(ds, segs, lmax, args.labels)
    cfg = args.recipe.train
    tr_labels = [el for el in labels if el.index in set(train_eps)]
    va_labels = [el for el in labels if el.index in set(val_eps)]
    train_fs = D.build_frame_set(ds, tr_labels, cfg.frame_stride, args.recipe, args.cache, args.progress,
                                 cfg.other_stride)
    val_fs = D.build_frame_set(ds, va_labels, max(1, cfg.frame_stride), args.recipe, args.cache, args.progress,
                               cfg.other_stride) if va_labels else None

    critic = M.load(out) if will_resume(out, args.resume) else M.build(args.recipe, seed=args.seed)
    base = np.arange(len(train_fs))
    aci_rows = base[train_fs.aci]
    epoch_rows = np.concatenate([base] + [aci_rows] * max(0, args.aci_oversample - 1))
    val_rows = validation_rows(len(val_fs), args.max_val_frames, args.seed) if val_fs is not None else None
    meta = {"labels": dataclasses.asdict(args.labels), "lmax": lmax, "source": args.source, "seed": args.seed,
            "data": [str(d) for d in args.data], "train_episodes": train_eps, "val_episodes": val_eps}

    def batch_loss(rows: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        tiles = train_fs.images(rows)
        if cfg.augment:
            tiles = augment(tiles, rng)
        inputs = critic.batch_inputs(tiles, [train_fs.subtask[i] for i in rows])
        targets = critic.target_ids([train_fs.text[i] for i in rows])
        dec_in = torch.cat([torch.full((len(rows), 1), critic.decoder_start_id), targets[:, :1]], dim=1)
        logits = critic.model(**inputs, decoder_input_ids=dec_in).logits
        return loss_fn(critic, logits, targets, cfg.bin_sigma)

    def metrics(history: list[dict[str, Any]]) -> dict[str, Any]:
        return {"recipe": args.recipe.name, "parameters": critic.num_parameters(), "seed": args.seed,
                "train_frames": len(train_fs), "val_frames": len(val_fs) if val_fs else 0,
                "aci_oversample": args.aci_oversample, "bin_sigma": cfg.bin_sigma, "epochs": history,
                "final": history[-1] if history else {}}

    loop = Loop(out=out, optim=cfg, module=critic.model, params=critic.trainable_parameters(), epoch_rows=epoch_rows,
                batch_loss=batch_loss, save=lambda done: critic.save(out, {**meta, "epochs_done": done}),
                metrics=metrics,
                validate=(lambda: validate(critic, val_fs, val_rows)) if val_fs is not None and val_rows is not None
                else None,
                seed=args.seed, resume=args.resume, progress=args.progress)
    return loop.run()
