"""Offline evaluation of a Critic checkpoint on recorded (held-out) episodes; figures as in ``metrics``.

Every frame that lies in a true segment is evaluated against that segment's subtask, with the checkpoint's own
label config and L_max^g (so true values are on the scale the Critic was trained on). Latency is measured on one
thread for single observations, the way the server answers (three 224² frames in, tiling included).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.calibrate import load_calibration
from services.critic.learned.decoding import DEFAULT_DECODE, DecodeConfig, predict
from services.critic.learned.labels import LabelConfig
from services.critic.learned.metrics import EpisodePredictions, MetricConfig, OtherAnswers, compute, json_safe

GOALS = {"voc": 0.95, "aci_recall": 0.95, "false_alarms_per_episode": 0.1, "hz": 20.0}


def checkpoint_labels(path: Path) -> tuple[LabelConfig, dict[str, float], str]:
    """The label config, L_max^g and label source a checkpoint was trained with."""
    meta = json.loads((Path(path) / "critic.json").read_text())
    if "lmax" not in meta:
        raise ValueError(f"{path}: critic.json has no lmax (not a trained checkpoint)")
    return LabelConfig(**meta["labels"]), dict(meta["lmax"]), meta.get("source", "gt")


def predict_episode(critic: M.CriticModel, ds: Any, el: D.EpisodeLabels, batch: int = 32,
                    decode: DecodeConfig = DEFAULT_DECODE, recall_window: int = 10,
                    other_stride: int = 5) -> EpisodePredictions:
    """The Critic's verdict on every labeled frame of one episode, plus each accident's ``<aci>`` shares up to
    ``recall_window`` frames past its onset (asking the accident's subtask past its segment's end, as the runtime
    would), plus, on every ``other_stride``-th frame, the questions about each subtask that does not run there but
    has a target (0 = none)."""
    kind = np.full(el.length, "", dtype=object)
    value = np.full(el.length, np.nan)
    p_aci = np.zeros(el.length)
    bin_value = np.full(el.length, np.nan)
    extra: dict[int, list[int]] = {}  # frame -> onsets whose subtask must be asked there (past a segment's end)
    asked: dict[int, dict[int, float]] = {}  # onset -> frame -> p_aci of those questions
    onset_subtask: dict[int, str] = {}
    for seg in el.segments:
        if seg.onset is not None:
            asked[seg.onset] = {}
            onset_subtask[seg.onset] = seg.subtask
            for f in range(seg.onset, min(el.length, seg.onset + recall_window + 1)):
                if f >= seg.end and el.subtask[f] != seg.subtask:
                    extra.setdefault(f, []).append(seg.onset)
    other: list[tuple[int, str, str, float]] = []  # (frame, subtask, kind, value)
    # queue entries: (frame, subtask asked, why: "own" | "onset" | "other", the onset when "onset", tile)
    buf: list[tuple[int, str, str, int, np.ndarray]] = []

    def flush() -> None:
        res = predict(critic, np.stack([e[-1] for e in buf]), [e[1] for e in buf], decode)
        for (f, g, why, onset, _), r in zip(buf, res, strict=True):
            p = r.p_aci if r.verdict.kind != "no_verdict" else 0.0
            if why == "other":
                other.append((f, g, r.verdict.kind, np.nan if r.verdict.value is None else r.verdict.value))
            elif why == "onset":
                asked[onset][f] = p
            else:
                kind[f] = r.verdict.kind
                p_aci[f] = p
                bin_value[f] = r.bin_value
                if r.verdict.value is not None:
                    value[f] = r.verdict.value
        buf.clear()

    for f, tile in enumerate(D.episode_tiles(ds, el.index, critic.recipe.cameras, critic.recipe.view_size,
                                             critic.recipe.crops)):
        if el.subtask[f]:
            buf.append((f, str(el.subtask[f]), "own", -1, tile))
            if other_stride and f % other_stride == 0:
                buf.extend((f, g, "other", -1, tile) for g, v in el.other.items() if np.isfinite(v[f]))
        buf.extend((f, onset_subtask[o], "onset", o, tile) for o in extra.get(f, []))
        if len(buf) >= batch:
            flush()
    if buf:
        flush()
    onset_p = {seg.onset: np.array([asked[seg.onset].get(f, p_aci[f])
                                    for f in range(seg.start, min(el.length, seg.onset + recall_window + 1))])
               for seg in el.segments if seg.onset is not None}
    frames, subtasks, kinds, values = zip(*other, strict=True) if other else ((), (), (), ())
    answers = OtherAnswers(np.array(frames, dtype=int), tuple(subtasks), np.array(kinds, dtype=object),
                           np.array(values, dtype=float))
    return EpisodePredictions(el, kind, value, p_aci, bin_value, onset_p, decode.aci_threshold, answers)


def measure_latency(critic: M.CriticModel, ds: Any, el: D.EpisodeLabels, n: int = 200) -> dict[str, float]:
    """Single-observation latency on one thread: raw camera frames -> tiles -> verdict."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        streams = [ds.iter_frames(el.index, c) for c in critic.recipe.cameras]
        frames = [dict(zip(critic.recipe.cameras, views, strict=True))
                  for _, views in zip(range(n), zip(*streams, strict=True), strict=False)]
        subtask = next((s for s in el.subtask if s), "")
        for obs in frames[:5]:
            predict(critic, critic.tile(obs)[None], [subtask])
        times = []
        for obs in frames:
            t0 = time.perf_counter()
            predict(critic, critic.tile(obs)[None], [subtask])
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    ms = np.array(times) * 1000
    return {"calls": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "hz": float(1000.0 / ms.mean()), "threads": 1}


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


def run_predictions(critic: M.CriticModel, ds: Any, labels: list[D.EpisodeLabels], progress: bool = True,
                    decode: DecodeConfig = DEFAULT_DECODE, other_stride: int = 5) -> list[EpisodePredictions]:
    """Predictions for every episode in ``labels``, with a progress bar (``predict_episode``)."""
    from tqdm import tqdm

    return [predict_episode(critic, ds, el, decode=decode, other_stride=other_stride)
            for el in tqdm(labels, desc="evaluating", unit="ep", disable=not progress)]


def evaluate(args: EvalArgs) -> dict[str, Any]:
    """Evaluate a checkpoint on a dataset; writes and returns the figures."""
    torch.set_num_threads(args.threads)
    critic = M.load(args.checkpoint)
    label_cfg, lmax, source = checkpoint_labels(args.checkpoint)
    source = args.source or source
    ds = D.open_dataset(args.data)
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
        "checkpoint_sha256": M.checkpoint_sha256(args.checkpoint),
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
