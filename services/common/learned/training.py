"""The training loop every learned model uses: AdamW with warm-up and a cosine or linear schedule, gradient
clipping, an optional exponential moving average of the weights, validation after each epoch, a checkpoint and
``metrics.json`` after each epoch, and resume.

A model hands the loop its parameters, the sample rows of one epoch, a batch loss and a validation; the loop owns
the optimizer, the schedule, the shuffling, the progress bar and ``train_state.pt`` (optimizer, scheduler, epoch,
history, RNG), from which a resumed run continues where the last finished epoch left it.
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from trisystem.jsonable import json_safe

STATE_FILE = "train_state.pt"
METRICS_FILE = "metrics.json"


@dataclass(frozen=True)
class OptimConfig:
    """Optimizer and schedule of a recipe."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    epochs: int = 8
    batch_size: int = 32
    warmup_frac: float = 0.05
    schedule: str = "cosine"  # "cosine" or "linear" (decay to 0 over all steps)
    freeze_vision: bool = False
    grad_clip: float = 1.0
    # the decay of an exponential moving average of the weights (0: none); with it, validation and every saved
    # checkpoint use the average instead of the last update's weights
    ema: float = 0.0


@dataclass(kw_only=True)
class RunArgs:
    """What every training run takes besides its recipe: the datasets (read as one), the output directory (the
    checkpoint, ``metrics.json``, ``train_state.pt``), the seed, the validation share, resume, threads, the tile
    cache (default ``out/cache``) and the progress bar."""

    data: list[Path]
    out: Path
    seed: int = 0
    val_fraction: float = 0.1
    resume: bool = False
    threads: int = 2
    cache_dir: Path | None = None
    progress: bool = True

    @property
    def cache(self) -> Path:
        return self.cache_dir or self.out / "cache"

    def seed_everything(self) -> None:
        """torch's threads, and Python's, numpy's and torch's generators seeded."""
        torch.set_num_threads(self.threads)
        random.seed(self.seed)
        np.random.seed(self.seed)
        torch.manual_seed(self.seed)


def lr_factor(cfg: OptimConfig, total: int) -> Callable[[int], float]:
    """The learning-rate multiplier per step: linear warm-up over ``warmup_frac``, then cosine or linear decay."""
    if cfg.schedule not in ("cosine", "linear"):
        raise ValueError(f"schedule must be 'cosine' or 'linear', got {cfg.schedule!r}")
    warm = int(cfg.warmup_frac * total)

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        frac = (step - warm) / max(1, total - warm)
        return 0.5 * (1 + math.cos(math.pi * frac)) if cfg.schedule == "cosine" else max(0.0, 1.0 - frac)

    return f

def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """A seeded train/validation split of episode indices (at least one validation episode when n > 1)."""
    if n < 1:
        raise ValueError("dataset has no episodes")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = 0 if n == 1 or val_fraction == 0 else max(1, round(n * val_fraction))
    return sorted(order[n_val:]), sorted(order[:n_val])


def validation_rows(n: int, at_most: int, seed: int) -> np.ndarray:
    """The validation samples a run scores every epoch: all ``n``, or a seeded sorted draw of ``at_most``."""
    rows = np.arange(n)
    return rows if n <= at_most else np.sort(np.random.default_rng(seed).choice(rows, at_most, replace=False))


def will_resume(out: Path, resume: bool) -> bool:
    """Whether a run asked to resume finds a state to resume from (else it starts afresh)."""
    return resume and (out / STATE_FILE).exists()


class EMA:
    """An exponential moving average of ``params``: after update n the average moves towards the weights by
    1 - min(decay, (1 + n) / (10 + n)), so that the first updates are not drowned by the random initialization."""

    def __init__(self, params: list[torch.nn.Parameter], decay: float) -> None:
        self.params = params
        self.decay = decay
        self.updates = 0
        self.shadow = [p.detach().clone() for p in params]

    @torch.no_grad()
    def update(self) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for s, p in zip(self.shadow, self.params, strict=True):
            s.lerp_(p.detach(), 1.0 - d)

    @contextlib.contextmanager
    def swapped_in(self) -> Iterator[None]:
        """The averaged weights in the parameters for the block's length, the trained ones back after it."""
        with torch.no_grad():
            trained = [p.detach().clone() for p in self.params]
            for p, s in zip(self.params, self.shadow, strict=True):
                p.copy_(s)
        try:
            yield
        finally:
            with torch.no_grad():
                for p, t in zip(self.params, trained, strict=True):
                    p.copy_(t)

    def state_dict(self) -> dict[str, Any]:
        """The average and the trained weights: the checkpoint holds the average, so a resumed run takes the
        weights it trains on from here."""
        return {"updates": self.updates, "shadow": self.shadow, "trained": [p.detach().clone() for p in self.params]}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        if state is None:
            raise ValueError("the run being resumed kept no weight average; resume it with ema = 0")
        self.updates = state["updates"]
        with torch.no_grad():
            for s, p, v, t in zip(self.shadow, self.params, state["shadow"], state["trained"], strict=True):
                s.copy_(v)
                p.copy_(t)


@dataclass
class Loop:
    """One training run. ``batch_loss(rows, rng)`` returns the loss of the samples ``rows`` (``rng`` for
    augmentation); ``validate()`` returns the epoch's validation figures; ``save(epochs_done)`` writes the
    checkpoint; ``metrics(history)`` is the document written to ``metrics.json``."""

    out: Path
    optim: OptimConfig
    module: torch.nn.Module
    params: list[torch.nn.Parameter]
    epoch_rows: np.ndarray
    batch_loss: Callable[[np.ndarray, np.random.Generator], torch.Tensor]
    save: Callable[[int], None]
    metrics: Callable[[list[dict[str, Any]]], dict[str, Any]]
    validate: Callable[[], dict[str, Any]] | None = None
    seed: int = 0
    resume: bool = False
    progress: bool = True

    def run(self) -> dict[str, Any]:
        """Train every epoch not done yet; returns the final ``metrics.json`` document ({} if none was written)."""
        cfg = self.optim
        self.out.mkdir(parents=True, exist_ok=True)
        if not 0.0 <= cfg.ema < 1.0:
            raise ValueError(f"ema must be in [0, 1), got {cfg.ema}")
        opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        ema = EMA(self.params, cfg.ema) if cfg.ema > 0 else None
        steps_per_epoch = math.ceil(len(self.epoch_rows) / cfg.batch_size)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor(cfg, steps_per_epoch * cfg.epochs))
        history: list[dict[str, Any]] = []
        start_epoch = 0
        rng = np.random.default_rng(self.seed)
        state_path = self.out / STATE_FILE
        if will_resume(self.out, self.resume):
            st = torch.load(state_path, weights_only=False)
            opt.load_state_dict(st["optimizer"])
            sched.load_state_dict(st["scheduler"])
            start_epoch = st["epoch"]
            history = st["history"]
            rng.bit_generator.state = st["rng"]
            torch.set_rng_state(st["torch_rng"])
            if ema is not None:
                ema.load_state_dict(st.get("ema"))
        for epoch in range(start_epoch, cfg.epochs):
            self.module.train()
            order = rng.permutation(self.epoch_rows)
            t0 = time.monotonic()
            losses = []
            bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                       disable=not self.progress)
            for step in bar:
                rows = np.sort(order[step * cfg.batch_size:(step + 1) * cfg.batch_size])
                loss = self.batch_loss(rows, rng)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update()
                losses.append(loss.item())
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                                      "lr": float(sched.get_last_lr()[0]), "seconds": time.monotonic() - t0}
            with ema.swapped_in() if ema is not None else contextlib.nullcontext():
                if self.validate is not None:
                    self.module.eval()
                    record["val"] = self.validate()
                history.append(record)
                if self.progress:
                    tqdm.write(json.dumps(json_safe(record)))
                self.save(epoch + 1)
            torch.save({"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch + 1,
                        "history": history, "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                        "ema": ema.state_dict() if ema is not None else None}, state_path)
            (self.out / METRICS_FILE).write_text(json.dumps(json_safe(self.metrics(history)), indent=2) + "\n")
        path = self.out / METRICS_FILE
        return json.loads(path.read_text()) if path.exists() else {}
