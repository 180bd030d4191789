"""The ``flow`` Cerebellum backend: the learned flow-matching policy from a checkpoint directory.

It reads the cameras and the joint state only; an observation's privileged block, if the twin sent one, is never
looked at (``Card.reads_privileged`` is false, and a test hands it observations with and without one). Requests
that arrive together are answered in one batched forward pass (``act_batch``), each with its own seeded noise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.cerebellum.backend import ActInput, CerebellumBackend
from services.cerebellum.flow import policy as P
from services.common.backend import BackendOptions, Card
from services.common.learned.checkpoint import checkpoint_sha256
from trisystem import vocabulary
from trisystem.observation import RobotObservation

MODELS = Path(__file__).resolve().parents[3] / "models" / "cerebellum"
DEFAULT_CHECKPOINT = MODELS / "flow"
DEV_CHECKPOINT = MODELS / "flow-dev"  # the best committed checkpoint while the goals are not met
# A state this many training standard deviations from the training mean is no robot pose the policy has seen; its
# normalized value would also push the network out of float32 range (a NaN chunk). The deviation is counted in
# units of at least STATE_UNIT_FLOOR (rad): a joint that barely moved in training (a gripper held shut) has a tiny
# standard deviation, and a pose 0.1 rad off it is still a pose.
MAX_STATE_DEVIATIONS = 1000.0
STATE_UNIT_FLOOR = 0.01


def committed_checkpoint() -> Path | None:
    """The checkpoint the project ships: ``flow`` (the default of the stack) if there is one, else ``flow-dev``."""
    return next((p for p in (DEFAULT_CHECKPOINT, DEV_CHECKPOINT) if (p / "flow.json").exists()), None)


@dataclass(frozen=True)
class FlowOptions(BackendOptions):
    checkpoint: str = ""  # a directory written by ``trisystem cerebellum train``; "" = models/cerebellum/flow
    threads: int = 1
    steps: int = 0  # Euler steps K; 0 = the checkpoint's
    # the sampler's temperature: the initial noise is scaled by it (1 is pi0's sampling; 0 integrates from the
    # prior's mean, one deterministic chunk per observation)
    noise_scale: float = 1.0
    image_size: int = 224  # the camera frames the robot sends; the policy resizes them to its views

    def __post_init__(self) -> None:
        if self.threads < 1 or self.steps < 0 or self.image_size < 1 or self.noise_scale < 0:
            raise ValueError(f"options threads={self.threads}, steps={self.steps}, image_size={self.image_size}, "
                             f"noise_scale={self.noise_scale} must be positive (steps and noise_scale may be 0)")


class FlowCerebellum(CerebellumBackend):
    """A_t from the flow policy on the three cameras, the joint state and the subtask text."""

    name = "flow"
    Options = FlowOptions
    options: FlowOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self.policy: P.Policy | None = None
        self.sha256 = ""
        self.path = Path(self.options.checkpoint or DEFAULT_CHECKPOINT)

    def load(self) -> None:
        torch.set_num_threads(self.options.threads)
        self.policy = P.load(self.path)
        self.sha256 = checkpoint_sha256(self.path)

    def _require(self) -> P.Policy:
        if self.policy is None:
            raise RuntimeError("FlowCerebellum used before load()")
        return self.policy

    @property
    def steps(self) -> int:
        return self.options.steps or self._require().config.steps

    def warmup(self) -> None:
        size = self.options.image_size
        obs = RobotObservation(images={c: np.zeros((size, size, 3), np.uint8) for c in self._require().config.views
                                       .cameras}, state=np.zeros(14, np.float32))
        for _ in range(3):
            self.act(obs, self.vocab.subtasks[0].text, self._require().config.horizon)

    def card(self) -> Card:
        p = self._require()
        c = p.config
        return Card(backend=self.name, checkpoint_sha256=self.sha256, cameras=c.views.cameras,
                    image_size=self.options.image_size, state_dim=c.state_dim, action_dim=c.action_dim,
                    horizon=c.horizon, task=self.vocab.task,
                    extra={"view_size": str(c.views.view_size), "steps": str(self.steps),
                           "noise_scale": str(self.options.noise_scale),
                           "parameters": str(p.num_parameters()), "phrasing": c.train.phrasing,
                           "labels": c.train.source, "checkpoint": str(self.path)})

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        return self.act_batch([ActInput(obs, subtask, horizon)])[0]

    def act_batch(self, items: Sequence[ActInput]) -> list[np.ndarray]:
        p = self._require()
        h = p.config.horizon
        for i in items:
            if i.horizon > h:
                raise ValueError(f"horizon {i.horizon} asked; this policy predicts chunks of at most {h} steps")
        tiles = np.stack([p.config.views.tile(i.obs.images) for i in items])
        states = np.stack([np.asarray(i.obs.state, np.float32) for i in items])
        deviations = (np.abs(states.astype(np.float64) - p.normalizer.state_mean)
                      / np.maximum(p.normalizer.state_std, STATE_UNIT_FLOOR))
        if (deviations > MAX_STATE_DEVIATIONS).any():
            row, joint = (int(k) for k in np.argwhere(deviations > MAX_STATE_DEVIATIONS)[0])
            raise ValueError(f"state entry {joint} = {states[row, joint]:g} is {deviations[row, joint]:.3g} training "
                             f"standard deviations (of at least {STATE_UNIT_FLOOR:g}) from the mean (at most "
                             f"{MAX_STATE_DEVIATIONS:g}): not a pose this policy can act from")
        noise = self.options.noise_scale * torch.stack(
            [torch.randn(h * p.config.action_dim, generator=torch.Generator().manual_seed(i.seed)) for i in items])
        chunks = p.predict(tiles, states, [i.subtask for i in items], noise, self.steps)
        return [c[: i.horizon] for c, i in zip(chunks, items, strict=True)]
