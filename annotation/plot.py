"""A per-episode figure like the paper's Fig. 3: EE paths with candidate waypoints, gripper state, segments."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from annotation.pipeline import EpisodeAnnotation
from annotation.segments import Segment, from_frames


def _bands(ax, segments: list[Segment], colors: dict[str, tuple], y: float, label: str) -> None:
    for s in segments:
        ax.barh(y, s.end - s.start, left=s.start, height=0.8, color=colors.get(s.label, (0.8, 0.8, 0.8)),
                edgecolor="white")
    ax.text(-5, y, label, ha="right", va="center", fontsize=8)


def plot_episode(path: Path, ee: dict[str, np.ndarray], grip: dict[str, np.ndarray], annotation: EpisodeAnnotation,
                 truth: list[str], title: str = "") -> Path:
    """Write the figure to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 7), gridspec_kw={"height_ratios": [3, 1.3, 1.2]})
    kf = [c.frame for c in annotation.candidates]
    t = np.arange(annotation.n_frames)
    ax = axes[0]
    for arm, p in ee.items():
        ax.plot(t, p[:, 2], label=f"{arm} EE height (m)")
        ax.plot(t, p[:, 1], "--", alpha=0.6, label=f"{arm} EE forward (m)")
    for c in annotation.candidates:
        ax.axvline(c.frame, color="k" if c.source.startswith(("open", "close")) else "grey", lw=0.7, alpha=0.6)
    ax.set_ylabel("EE position")
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    ax.set_title(title or "keyframe proposal and subtask grounding")
    ax = axes[1]
    for arm, g in grip.items():
        ax.plot(t, g, label=f"{arm} gripper")
    ax.scatter(kf, np.full(len(kf), 1.05), marker="v", color="k", s=12, label="candidate keyframes")
    ax.set_ylabel("opening")
    ax.legend(fontsize=7, ncol=3, loc="lower right")
    ax = axes[2]
    names = sorted({s.label for s in annotation.segments} | set(truth))
    cmap = plt.get_cmap("tab10")
    colors = {n: cmap(i % 10) for i, n in enumerate(names)}
    _bands(ax, from_frames(truth), colors, 1, "truth")
    _bands(ax, annotation.segments, colors, 0, "pipeline")
    ax.set_yticks([])
    ax.set_xlim(0, annotation.n_frames)
    ax.set_xlabel("frame (20 Hz)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colors[n]) for n in names]
    ax.legend(handles, [n or "(none)" for n in names], fontsize=7, ncol=3, loc="upper center",
              bbox_to_anchor=(0.5, -0.45))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
