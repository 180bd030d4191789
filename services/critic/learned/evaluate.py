"""Offline evaluation of a Critic checkpoint on recorded (held-out) episodes; figures as in ``metrics``.

Every frame that lies in a true segment is evaluated against that segment's subtask, with the checkpoint's own
label config and L_max^g (so true values are on the scale the Critic was trained on). Latency is measured on one
thread for single observations, the way the server answers (three 224² frames in, tiling included).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.common.learned.bench import latency, one_thread
from services.common.learned.checkpoint import checkpoint_sha256
from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.checkpoint import checkpoint_labels, load_calibration
from services.critic.learned.decoding import DEFAULT_DECODE, DecodeConfig, predict
from services.critic.learned.metrics import EpisodePredictions, MetricConfig, compute
from services.critic.learned.predictions import run_predictions
from trisystem.dataset.reader import open_dataset
from trisystem.jsonable import json_safe

GOALS = {"voc": 0.95, "aci_recall": 0.95, "false_alarms_per_episode": 0.1, "hz": 20.0}


def measure_latency(critic: M.CriticModel, ds: Any, el: D.EpisodeLabels, n: int = 200) -> dict[str, float]:
    """Single-observation latency on one thread: raw camera frames -> tiles -> verdict."""
    streams = [ds.iter_frames(el.index, c) for c in critic.recipe.cameras]
    frames = [dict(zip(critic.recipe.cameras, views, strict=True))
              for _, views in zip(range(n), zip(*streams, strict=True), strict=False)]
    subtask = next((s for s in el.subtask if s), "")
    with one_thread():
        return latency([lambda obs=obs: predict(critic, critic.tile(obs)[None], [subtask]) for obs in frames])


def plot(preds: list[EpisodePredictions], path: Path, n: int = 3) -> None:
    """Predicted vs true progress over time for the first ``n`` episodes (the paper's Fig. 5 bottom plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = preds[:n]
    fig, axes = plt.subplots(len(chosen), 1, figsize=(11, 2.6 * len(chosen)), squeeze=False)
    for ax, p in zip(axes[:, 0], chosen, strict=True):
        el = p.labels
        t = np.arange(el.length)
        ax.plot(t, el.value, color="0.55", lw=2, label="true V (MC label)")
        ax.plot(t, p.value, ".", ms=2.5, color="tab:blue", label="Critic V")
        for f in np.flatnonzero(p.kind == "anomaly"):
            ax.axvline(f, color="tab:red", lw=0.6, alpha=0.6)
        for seg in el.segments:
            ax.axvline(seg.start, color="0.85", lw=0.8)
            if seg.onset is not None:
                ax.axvspan(seg.onset, seg.end, color="tab:orange", alpha=0.2)
        title = f"episode {el.index}"
        if "scenario" in el.meta:
            title += f" ({el.meta['scenario']})"
        ax.set_title(title + " — red lines: <aci> verdicts, orange: true <aci> window", fontsize=9)
        ax.set_ylim(-1.05, 0.05)
        ax.set_ylabel("V")
    axes[-1, 0].set_xlabel("frame (20 Hz)")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass
class EvalArgs:
    checkpoint: Path
    data: list[Path]
    json_out: Path
    plot_out: Path | None = None
    episodes: list[int] | None = None
    latency_calls: int = 200
    threads: int = 1
    source: str | None = None
    progress: bool = True


def evaluate(args: EvalArgs) -> dict[str, Any]:
    """Evaluate a checkpoint on a dataset; writes and returns the figures."""
    torch.set_num_threads(args.threads)
    critic = M.load(args.checkpoint)
    label_cfg, lmax, source = checkpoint_labels(args.checkpoint)
    source = args.source or source
    ds = open_dataset(args.data)
    segs = D.episode_segments(ds, source, label_cfg, args.episodes)
    labels = D.label_episodes(ds, segs, lmax, label_cfg)
    calib = load_calibration(args.checkpoint)
    decode = DecodeConfig(aci_threshold=float(calib.get("aci_threshold", DEFAULT_DECODE.aci_threshold)))
    preds = run_predictions(critic, ds, labels, args.progress, decode)
    tau = {g: c["tau_succ"] for g, c in calib.get("subtasks", {}).items()}
    figures = compute(preds, tau, MetricConfig())
    lat = measure_latency(critic, ds, labels[0], args.latency_calls)
    scenarios: dict[str, int] = {}
    for el in labels:
        s = str(el.meta.get("scenario", "?"))
        scenarios[s] = scenarios.get(s, 0) + 1
    result = {
        "checkpoint": str(args.checkpoint),
        "checkpoint_sha256": checkpoint_sha256(args.checkpoint),
        "data": [str(d) for d in args.data],
        "label_source": source,
        "scenarios": scenarios,
        "parameters": critic.num_parameters(),
        "recipe": critic.recipe.name,
        "tau_succ": tau or "paper default",
        "aci_threshold": decode.aci_threshold,
        **figures,
        "latency": lat,
    }
    result["goals"] = {
        "voc>=0.95": bool(figures["voc"] >= GOALS["voc"]),
        "aci_recall>=0.95": bool(figures["aci_recall"] >= GOALS["aci_recall"]) if figures["aci_onsets"] else None,
        "false_alarms_per_episode<=0.1": bool(figures["false_alarms_per_episode"] <= GOALS["false_alarms_per_episode"]),
        "hz>=20": bool(lat["hz"] >= GOALS["hz"]),
    }
    if args.plot_out is not None:
        plot(_plot_choice(preds), args.plot_out)
        result["plot"] = str(args.plot_out)
    args.json_out.parent.mkdir(parents=True, exist_ok=True)
    result = json_safe(result)
    args.json_out.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _plot_choice(preds: list[EpisodePredictions]) -> list[EpisodePredictions]:
    """A few episodes to plot: one per scenario where the metadata says, anomalous ones first."""
    seen: dict[str, EpisodePredictions] = {}
    for p in sorted(preds, key=lambda p: not any(s.anomalous for s in p.labels.segments)):
        seen.setdefault(str(p.labels.meta.get("scenario", p.labels.index)), p)
    return list(seen.values())[:4]
