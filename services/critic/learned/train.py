"""Training the Critic: causal-LM cross-entropy on the verdict token (paper §3.3), validation every epoch, resume.

Writes to ``out``: the checkpoint (``model.safetensors``, ``config.json``, tokenizer, ``critic.json`` with the recipe,
the label config and L_max^g per subtask), ``metrics.json`` (per-epoch history) and ``train_state.pt`` (optimizer,
scheduler, epoch, RNG) from which ``--resume`` continues.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.decoding import DecodeConfig, predict
from services.critic.learned.labels import LabelConfig
from services.critic.learned.metrics import json_safe, other_subtask_figures, spearman
from trisystem.progress import TAU_SUCC

STATE_FILE = "train_state.pt"
METRICS_FILE = "metrics.json"


@dataclass
class TrainArgs:
    """One training run: recipe (with overrides), data, output, seed and the run's knobs."""

    data: list[Path]
    out: Path
    recipe: M.Recipe
    seed: int = 0
    source: str = "gt"
    labels: LabelConfig = field(default_factory=LabelConfig)
    val_fraction: float = 0.15
    resume: bool = False
    threads: int = 1
    aci_oversample: int = 4  # <aci> frames are rare (20 per accident): repeat them in each epoch
    max_val_frames: int = 800
    cache_dir: Path | None = None
    progress: bool = True


def _schedule(cfg: M.TrainConfig, total: int) -> Any:
    warm = int(cfg.warmup_frac * total)

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        frac = (step - warm) / max(1, total - warm)
        return 0.5 * (1 + math.cos(math.pi * frac)) if cfg.schedule == "cosine" else max(0.0, 1.0 - frac)

    if cfg.schedule not in ("cosine", "linear"):
        raise ValueError(f"schedule must be 'cosine' or 'linear', got {cfg.schedule!r}")
    return f


def _augment(tiles: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-image brightness/contrast jitter (±10 %): rendering and lighting vary, geometry does not."""
    x = tiles.astype(np.float32)
    gain = rng.uniform(0.9, 1.1, size=(len(x), 1, 1, 1)).astype(np.float32)
    bias = rng.uniform(-10, 10, size=(len(x), 1, 1, 1)).astype(np.float32)
    return np.clip(x * gain + bias, 0, 255).astype(np.uint8)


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
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / STATE_FILE
    resuming = args.resume and state_path.exists()
    ds = D.open_dataset(args.data)
    train_eps, val_eps = D.split_episodes(ds.num_episodes, args.val_fraction, args.seed)
    lmax = D.corpus_lmax(ds, train_eps, args.source, args.labels)
    segs = D.episode_segments(ds, args.source, args.labels)
    labels = D.label_episodes(ds, segs, lmax, args.labels)
    cfg = args.recipe.train
    cache = args.cache_dir or (out / "cache")
    tr_labels = [el for el in labels if el.index in set(train_eps)]
    va_labels = [el for el in labels if el.index in set(val_eps)]
    train_fs = D.build_frame_set(ds, tr_labels, cfg.frame_stride, args.recipe.cameras, args.recipe.view_size,
                                 cache, args.progress, args.recipe.crops, cfg.other_stride)
    val_fs = D.build_frame_set(ds, va_labels, max(1, cfg.frame_stride), args.recipe.cameras,
                               args.recipe.view_size, cache, args.progress, args.recipe.crops,
                               cfg.other_stride) if va_labels else None

    critic = M.load(out) if resuming else M.build(args.recipe, seed=args.seed)
    critic.model.train()
    params = M.trainable_parameters(critic)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    base = np.arange(len(train_fs))
    aci_rows = base[train_fs.aci]
    epoch_rows = np.concatenate([base] + [aci_rows] * max(0, args.aci_oversample - 1))
    steps_per_epoch = math.ceil(len(epoch_rows) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(cfg, steps_per_epoch * cfg.epochs))
    history: list[dict[str, Any]] = []
    start_epoch = 0
    rng = np.random.default_rng(args.seed)
    if resuming:
        st = torch.load(state_path, weights_only=False)
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        start_epoch = st["epoch"]
        history = st["history"]
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
    val_rows = None
    if val_fs is not None:
        vr = np.arange(len(val_fs))
        val_rows = vr if len(vr) <= args.max_val_frames else np.sort(
            np.random.default_rng(args.seed).choice(vr, args.max_val_frames, replace=False))
    meta = {"labels": dataclasses.asdict(args.labels), "lmax": lmax, "source": args.source, "seed": args.seed,
            "data": [str(d) for d in args.data], "train_episodes": train_eps, "val_episodes": val_eps}
    for epoch in range(start_epoch, cfg.epochs):
        critic.model.train()
        order = rng.permutation(epoch_rows)
        t0 = time.monotonic()
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not args.progress)
        for step in bar:
            rows = np.sort(order[step * cfg.batch_size:(step + 1) * cfg.batch_size])
            tiles = train_fs.images(rows)
            if cfg.augment:
                tiles = _augment(tiles, rng)
            inputs = critic.batch_inputs(tiles, [train_fs.subtask[i] for i in rows])
            targets = critic.target_ids([train_fs.text[i] for i in rows])
            dec_in = torch.cat([torch.full((len(rows), 1), critic.decoder_start_id), targets[:, :1]], dim=1)
            logits = critic.model(**inputs, decoder_input_ids=dec_in).logits
            loss = loss_fn(critic, logits, targets, cfg.bin_sigma)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            sched.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                                  "lr": float(sched.get_last_lr()[0]), "seconds": time.monotonic() - t0}
        if val_fs is not None and val_rows is not None:
            record["val"] = validate(critic, val_fs, val_rows)
        history.append(record)
        if args.progress:
            tqdm.write(json.dumps(json_safe(record)))
        critic.save(out, {**meta, "epochs_done": epoch + 1})
        torch.save({"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch + 1,
                    "history": history, "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()},
                   state_path)
        _write_metrics(out, args, critic, history, len(train_fs), len(val_fs) if val_fs else 0)
    return json.loads((out / METRICS_FILE).read_text()) if (out / METRICS_FILE).exists() else {}


def _write_metrics(out: Path, args: TrainArgs, critic: M.CriticModel, history: list[dict[str, Any]],
                   n_train: int, n_val: int) -> None:
    doc = {"recipe": args.recipe.name, "parameters": critic.num_parameters(), "seed": args.seed,
           "train_frames": n_train, "val_frames": n_val, "aci_oversample": args.aci_oversample,
           "bin_sigma": args.recipe.train.bin_sigma, "epochs": history, "final": history[-1] if history else {}}
    (out / METRICS_FILE).write_text(json.dumps(json_safe(doc), indent=2) + "\n")
