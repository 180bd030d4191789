"""Predicted against demonstrated joint trajectories on held-out episodes: the policy is asked for a chunk at
frames 0, H, 2H, ... of a recorded episode (its recorded observation and prompt) and the chunks are laid end to
end beside the demonstration's actions, joint by joint."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from services.cerebellum.flow import policy as P
from services.cerebellum.flow.data import frame_prompts
from services.common.learned.tiles import episode_tiles
from trisystem.dataset.reader import DatasetUnion

JOINTS = (0, 1, 2, 6, 7, 8, 9, 13)  # waist, shoulder, elbow and gripper of each arm


def open_loop(policy: P.Policy, ds: DatasetUnion, episode: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, demonstrated) actions (T, A) of one episode, chunk after chunk from recorded observations;
    predicted rows are NaN where the frame had no prompt."""
    ep = ds.episode(episode)
    h = policy.config.horizon
    prompts = frame_prompts(ep, policy.config)
    pred = np.full(ep.action.shape, np.nan, np.float32)
    g = torch.Generator().manual_seed(seed)
    for t, tile in enumerate(episode_tiles(ds, episode, policy.config.views)):
        if t % h or not prompts[t]:
            continue
        noise = torch.randn((1, h * policy.config.action_dim), generator=g)
        chunk = policy.predict(tile[None], ep.state[t:t + 1].astype(np.float32), [str(prompts[t])], noise)[0]
        pred[t:t + h] = chunk[: len(pred) - t]
    return pred, ep.action.astype(np.float32)


def plot_trajectories(policy: P.Policy, ds: DatasetUnion, episodes: Sequence[int], path: Path) -> None:
    """One panel row per episode, one column per joint of ``JOINTS``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = list(episodes)
    fig, axes = plt.subplots(len(eps), len(JOINTS), figsize=(2.4 * len(JOINTS), 2.0 * len(eps)), squeeze=False)
    for row, e in zip(axes, eps, strict=True):
        pred, demo = open_loop(policy, ds, e)
        t = np.arange(len(demo)) / 20.0
        for ax, j in zip(row, JOINTS, strict=True):
            ax.plot(t, demo[:, j], color="0.5", lw=1.5, label="demonstrated")
            ax.plot(t, pred[:, j], color="tab:blue", lw=0.9, label="predicted")
            ax.set_title(f"ep {e} joint {j}", fontsize=7)
            ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
