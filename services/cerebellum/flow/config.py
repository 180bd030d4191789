"""What defines a flow policy: how it sees (views), its sizes, its chunk and sampling, what it trains on."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from services.common.learned.tiles import ViewSpec
from services.common.learned.training import OptimConfig
from trisystem.views import TABLE_CROPS, check_box

PHRASINGS = ("plain", "arm_explicit", "instruction")
PREDICTS = ("velocity", "chunk")


@dataclass(frozen=True)
class FlowTrainConfig(OptimConfig):
    """The toolkit's optimizer and schedule, and which demonstration frames become samples."""

    lr: float = 5e-4
    weight_decay: float = 1e-4
    epochs: int = 4
    batch_size: int = 64
    frame_stride: int = 3  # every n-th frame starts a sample (neighbours are near duplicates)
    source: str = "auto"  # subtask labels: "auto" (the annotation pipeline, the paper's) or "gt" (the twin's truth)
    # the prompt: the subtask as labelled ("plain"), its arm-explicit phrasing, or the global instruction (Single)
    phrasing: str = "plain"
    left_arm_bowls: bool = True  # False: leave out the bowl attempts the left arm served (Table 2)
    augment: bool = True
    shift: int = 0  # random translation of each view by up to this many pixels (0: none), on top of ``augment``
    # weight of an auxiliary loss: the objects' poses (the recording's environment state) regressed from the views'
    # keypoints; a training target only, the policy never reads them (0: none)
    pose_loss: float = 0.0

    def __post_init__(self) -> None:
        if self.phrasing not in PHRASINGS:
            raise ValueError(f"phrasing must be one of {PHRASINGS}, got {self.phrasing!r}")
        if self.source not in ("auto", "gt"):
            raise ValueError(f"source must be 'auto' or 'gt', got {self.source!r}")
        if self.shift < 0:
            raise ValueError(f"shift must be >= 0, got {self.shift}")
        if self.pose_loss < 0:
            raise ValueError(f"pose_loss must be >= 0, got {self.pose_loss}")
        if self.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {self.frame_stride}")


@dataclass(frozen=True)
class FlowConfig:
    """The policy: ``views`` of the cameras, a conv encoder per view (shared weights) with spatial-softmax
    keypoints, the 14-D state, the subtask's sentence embedding, and an MLP velocity field over an
    ``horizon`` x ``action_dim`` chunk integrated in ``steps`` Euler steps."""

    name: str = "small"
    views: ViewSpec = field(default_factory=lambda: ViewSpec(view_size=64, crops=dict(TABLE_CROPS)))
    channels: tuple[int, ...] = (32, 64, 64)  # conv stages (stride 2, 2, 1), then ``keypoints`` maps
    keypoints: int = 32
    hidden: int = 256
    blocks: int = 3
    horizon: int = 20
    steps: int = 10
    predict: str = "chunk"  # what the network outputs: the velocity (pi0's) or the clean chunk (model.py says why)
    relative_arms: bool = True  # arm actions relative to the state (pi0's for ALOHA) or absolute (processor.py)
    state_dim: int = 14
    action_dim: int = 14
    pose_dim: int = 0  # outputs of the pose head (the recording's environment state; the trainer sets it); 0: none
    # the condition also reads the pose head's estimate of where the objects are (from the views and the state, never
    # the recording's poses): the chunk then depends on a few numbers, not on 192 keypoints (needs ``pose_loss``)
    pose_condition: bool = False
    train: FlowTrainConfig = field(default_factory=FlowTrainConfig)

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.steps < 1:
            raise ValueError(f"horizon and steps must be >= 1, got {self.horizon} and {self.steps}")
        if self.pose_condition and self.train.pose_loss <= 0:
            raise ValueError("pose_condition reads the pose head, which only pose_loss > 0 trains")
        if self.predict not in PREDICTS:
            raise ValueError(f"predict must be one of {PREDICTS}, got {self.predict!r}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(raw: dict[str, Any]) -> FlowConfig:
        raw = dict(raw)
        v = dict(raw["views"])
        raw["views"] = ViewSpec(view_size=v["view_size"], cameras=tuple(v["cameras"]),
                                crops={c: check_box(b) for c, b in v.get("crops", {}).items()})
        raw["channels"] = tuple(raw["channels"])
        raw["train"] = FlowTrainConfig(**raw["train"])
        raw.setdefault("predict", "velocity")  # checkpoints written before the switch predicted the velocity
        return FlowConfig(**raw)


# "grasp": the measures that moved the arm onto the object in services/cerebellum/README.md ("Where the arm stops"):
# shifted views, the weights' average, the pose head read by the condition, absolute arm targets, longer training
RECIPES: dict[str, FlowConfig] = {
    "small": FlowConfig(),
    "grasp": FlowConfig(name="grasp", pose_condition=True, relative_arms=False,
                        train=FlowTrainConfig(epochs=14, shift=4, ema=0.999, pose_loss=1.0)),
}


def get_config(name: str, **overrides: Any) -> FlowConfig:
    """A recipe by name with top-level fields replaced."""
    if name not in RECIPES:
        raise ValueError(f"unknown flow recipe {name!r}; available: {sorted(RECIPES)}")
    return dataclasses.replace(RECIPES[name], **overrides)
