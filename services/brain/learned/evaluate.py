"""Offline evaluation of a Brain checkpoint on held-out annotated episodes: next-subtask accuracy at the moments
the runtime asks (``data``), by moment kind and by subtask, the confusion matrix of predicted against true next
subtask (no plan as its own column), completion and accident moments by their offset in frames from the boundary
they ask about (the labels' switch), and ``Plan`` latency on one thread (three 224² frames in, tiling included)."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.brain.learned.backend import Florence2Brain
from services.brain.learned.bench import plan_latency
from services.brain.learned.data import KINDS, build_samples
from services.brain.learned.decoding import DecodeConfig, plan
from services.common.learned.checkpoint import checkpoint_sha256
from trisystem import vocabulary
from trisystem.dataset.reader import open_dataset
from trisystem.intervals import wilson
from trisystem.jsonable import json_safe

NO_PLAN = "<no plan>"
GOALS = {"accuracy": 0.98, "p50_ms": 60.0, "p99_ms": 120.0}


@dataclass
class EvalArgs:
    checkpoint: Path
    data: list[Path]
    json_out: Path
    plot_out: Path | None = None
    source: str | None = None
    latency_calls: int = 100
    decode: DecodeConfig = DecodeConfig()
    progress: bool = True


def evaluate(args: EvalArgs) -> dict[str, Any]:
    """Evaluate a checkpoint; writes and returns the figures."""
    backend = Florence2Brain({"checkpoint": str(args.checkpoint), "min_prob": str(args.decode.min_prob)})
    backend.load()
    brain = backend.brain
    assert brain is not None
    cfg = brain.recipe.train
    if args.source:
        cfg = dataclasses.replace(cfg, source=args.source)
    ds = open_dataset(args.data)
    s = build_samples(ds, range(ds.num_episodes), cfg, brain.recipe, args.json_out.parent / "brain-eval-cache",
                      progress=args.progress)
    instruction = vocabulary.load().instruction
    preds: list[str] = []
    for start in range(0, len(s), 32):
        rows = np.arange(start, min(len(s), start + 32))
        answers = plan(brain, s.tiles[rows], [instruction] * len(rows), [s.moments[i].memory for i in rows],
                       args.decode)
        preds += [a.subtask or NO_PLAN for a in answers]
    truth = [m.target for m in s.moments]
    right = [p == t for p, t in zip(preds, truth, strict=True)]
    by_kind, by_subtask = Counter[str](), Counter[str]()
    n_kind, n_subtask = Counter[str](), Counter[str]()
    by_offset: dict[str, dict[int, list[int]]] = {}
    for m, ok in zip(s.moments, right, strict=True):
        n_kind[m.kind] += 1
        by_kind[m.kind] += ok
        n_subtask[m.target] += 1
        by_subtask[m.target] += ok
        if m.offset is not None and m.kind in ("completed", "accident"):
            cell = by_offset.setdefault(m.kind, {}).setdefault(m.offset, [0, 0])
            cell[0] += ok
            cell[1] += 1
    labels = list(dict.fromkeys(brain.answers + [NO_PLAN]))
    confusion = {t: {p: 0 for p in labels} for t in brain.answers}
    for p, t in zip(preds, truth, strict=True):
        confusion[t][p] += 1
    k, n = sum(right), len(right)
    lat = plan_latency(backend, args.latency_calls)
    result = {
        "checkpoint": str(args.checkpoint), "checkpoint_sha256": checkpoint_sha256(args.checkpoint),
        "data": [str(d) for d in args.data], "label_source": cfg.source, "arm_explicit": cfg.arm_explicit,
        "episodes": ds.num_episodes, "samples": n, "accuracy": k / n, "accuracy_ci95": wilson(k, n),
        "no_plan_rate": preds.count(NO_PLAN) / n,
        "by_kind": {kd: {"accuracy": by_kind[kd] / n_kind[kd], "ci95": wilson(by_kind[kd], n_kind[kd]),
                         "samples": n_kind[kd]} for kd in KINDS if n_kind[kd]},
        "by_subtask": {g: {"accuracy": by_subtask[g] / n_subtask[g], "samples": n_subtask[g]} for g in n_subtask},
        "by_offset": {kd: {str(o): {"right": c[0], "samples": c[1]} for o, c in sorted(cells.items())}
                      for kd, cells in by_offset.items()},
        "confusion": confusion, "latency": lat,
        "goals": {"accuracy>=0.98": k / n >= GOALS["accuracy"], "p50<=60ms": lat["p50_ms"] <= GOALS["p50_ms"],
                  "p99<=120ms": lat["p99_ms"] <= GOALS["p99_ms"]},
    }
    if args.plot_out is not None:
        plot_confusion(confusion, args.plot_out)
        result["plot"] = str(args.plot_out)
    args.json_out.parent.mkdir(parents=True, exist_ok=True)
    args.json_out.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    return result


def plot_confusion(confusion: dict[str, dict[str, int]], path: Path) -> None:
    """The confusion matrix as a heat map, rows true next subtask, columns predicted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = list(confusion), list(next(iter(confusion.values())))
    m = np.array([[confusion[r][c] for c in cols] for r in rows], dtype=float)
    share = m / np.maximum(m.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(cols), 1.0 + 0.6 * len(rows)))
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(rows)):
        for j in range(len(cols)):
            if m[i, j]:
                ax.text(j, i, int(m[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.5 else "black")
    ax.set_xticks(range(len(cols)), [c.replace("pick and place the ", "") for c in cols], rotation=40, ha="right",
                  fontsize=7)
    ax.set_yticks(range(len(rows)), [r.replace("pick and place the ", "") for r in rows], fontsize=7)
    ax.set_xlabel("predicted next subtask")
    ax.set_ylabel("true next subtask")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
