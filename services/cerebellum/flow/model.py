"""The flow-matching policy (pi0's formulation, small): a velocity field v(x_tau, tau | c) over an action chunk,
trained to carry Gaussian noise (tau = 0) to the demonstrated chunk (tau = 1) along straight lines, and sampled by
integrating it from noise in ``steps`` Euler steps.

The network either outputs the velocity itself (``predict="velocity"``, pi0's) or the clean chunk x1_hat, from
which the velocity is (x1_hat - x_tau) / (1 - tau) (``predict="chunk"``). The two define the same flow; they
differ in what a finite network leaves behind. A velocity net must cancel the prior's noise exactly, and what it
misses stays in the sampled chunk as step-to-step jitter (measured: 0.117 rad per step against the
demonstrations' 0.005). With the chunk predicted, the last Euler step lands on the network's own output.

The condition c: each camera view through one conv encoder (weights shared across views) ending in
``keypoints`` spatial-softmax keypoints (image coordinates, the usual visuomotor feature), the normalized 14-D
joint state, and the subtask's sentence embedding (``services.common.learned.text``) projected down. The velocity
field is an MLP over the flattened chunk with residual blocks modulated by c and by tau (FiLM).

With ``pose_dim``, a small head regresses the objects' poses from the keypoints and the joint state (a wrist view
places an object only with the arm's pose), an auxiliary loss in training, so that the keypoints must say where
the objects are. Its actions read the head only with ``pose_condition``, and then its estimate, made from the views
and the state like everything else the policy reads.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from services.cerebellum.flow.config import FlowConfig
from services.common.learned.text import EMBEDDING_DIM

TEXT_FEATURES = 64


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) feature maps -> (B, 2K): the expected (x, y) of each map's softmax, in [-1, 1]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, k, h, w = x.shape
        p = torch.softmax(x.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device)
        return torch.cat([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=1)


class ViewEncoder(nn.Module):
    """One camera view (B, 3, V, V) -> (B, 2 * keypoints)."""

    def __init__(self, channels: tuple[int, ...], keypoints: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride=2 if i < 2 else 1, padding=2 if i == 0 else 1),
                       nn.GroupNorm(8, c), nn.SiLU()]
            c_in = c
        layers.append(nn.Conv2d(c_in, keypoints, 1))
        self.net = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.keypoints(self.net(x))


class FiLMBlock(nn.Module):
    """x + MLP(x) with the hidden layer scaled and shifted by the condition."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.fc1 = nn.Linear(hidden, hidden)
        self.film = nn.Linear(hidden, 2 * hidden)
        self.fc2 = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).chunk(2, dim=-1)
        h = nn.functional.silu(self.fc1(self.norm(x)) * (1 + scale) + shift)
        return x + self.fc2(h)


def time_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of the flow time tau in [0, 1], (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, device=tau.device) * (-math.log(1000.0) / max(1, half - 1)))
    angles = tau[:, None] * freqs[None] * 2 * math.pi
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class FlowPolicy(nn.Module):
    """v_theta(x_tau, tau | views, state, subtask) and its sampler."""

    def __init__(self, config: FlowConfig) -> None:
        super().__init__()
        self.config = config
        n_views = len(config.views.cameras)
        self.encoder = ViewEncoder(config.channels, config.keypoints)
        self.text = nn.Linear(EMBEDDING_DIM, TEXT_FEATURES)
        features = n_views * 2 * config.keypoints
        cond_in = features + config.state_dim + TEXT_FEATURES + (config.pose_dim if config.pose_condition else 0)
        self.cond = nn.Sequential(nn.Linear(cond_in, config.hidden), nn.SiLU(), nn.Linear(config.hidden, config.hidden))
        self.time = nn.Sequential(nn.Linear(64, config.hidden), nn.SiLU())
        chunk = config.horizon * config.action_dim
        self.inp = nn.Linear(chunk, config.hidden)
        self.blocks = nn.ModuleList(FiLMBlock(config.hidden) for _ in range(config.blocks))
        self.out = nn.Linear(config.hidden, chunk)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.poses = (nn.Sequential(nn.Linear(features + config.state_dim, config.hidden), nn.SiLU(),
                                    nn.Linear(config.hidden, config.pose_dim)) if config.pose_dim else None)

    def features(self, tiles: torch.Tensor) -> torch.Tensor:
        """Every view's keypoints, (B, n * 2K), from tiled views (B, V, n*V, 3) uint8."""
        b, v = tiles.shape[0], self.config.views.view_size
        x = tiles.float().div(255.0).sub(0.5).div(0.25)
        views = x.reshape(b, v, -1, v, 3).permute(0, 2, 4, 1, 3).reshape(-1, 3, v, v)  # (B * n, 3, V, V)
        return self.encoder(views).reshape(b, -1)

    def condition(self, features: torch.Tensor, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """c from the views' ``features``, the normalized state (B, 14) and text embeddings (B, 384), and with
        ``pose_condition`` the pose head's estimate from the first two."""
        parts = [features, state, self.text(text)]
        if self.config.pose_condition:
            parts.append(self.pose(features, state))
        return self.cond(torch.cat(parts, dim=-1))

    def pose(self, features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The pose head's normalized poses (B, pose_dim) from the views' features and the normalized state."""
        if self.poses is None:
            raise RuntimeError("this policy has no pose head (pose_dim 0)")
        return self.poses(torch.cat([features, state], dim=-1))

    def head(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The network's output at flattened chunks x (B, H * A): the velocity or the clean chunk (``predict``)."""
        c = cond + self.time(time_features(tau, 64))
        h = self.inp(x)
        for block in self.blocks:
            h = block(h, c)
        return self.out(h)

    def velocity(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """v(x_tau, tau | c) for flattened chunks x (B, H * A), tau < 1."""
        out = self.head(x, tau, cond)
        if self.config.predict == "velocity":
            return out
        return (out - x) / (1 - tau[:, None])

    def loss(self, cond: torch.Tensor, target: torch.Tensor, generator: torch.Generator | None = None
             ) -> torch.Tensor:
        """Conditional flow matching on normalized target chunks (B, H, A): x_tau = (1 - tau) noise + tau target,
        regressed on the velocity target - noise, or on the target itself (``predict``); tau drawn from Beta(1.5, 1)
        (more weight near the data end)."""
        x1 = target.reshape(len(target), -1)
        x0 = torch.randn(x1.shape, generator=generator)
        tau = torch.distributions.Beta(1.5, 1.0).sample((len(x1),))
        xt = (1 - tau[:, None]) * x0 + tau[:, None] * x1
        goal = x1 - x0 if self.config.predict == "velocity" else x1
        return nn.functional.mse_loss(self.head(xt, tau, cond), goal)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Integrate from ``noise`` (B, H * A) to a normalized chunk (B, H, A) in ``steps`` Euler steps."""
        k = steps or self.config.steps
        x = noise
        for i in range(k):
            tau = torch.full((len(x),), i / k)
            x = x + self.velocity(x, tau, cond) / k
        return x.reshape(len(x), self.config.horizon, self.config.action_dim)
