"""The Critic's answer, as every part reads it: the scheduler, the Critic's backends and its evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

VerdictKind = Literal["progress", "anomaly", "no_verdict"]


@dataclass(frozen=True)
class Verdict:
    """One Critic answer. ``progress``: value in [-1, 0] and its bin; ``anomaly``: the model said <aci>;
    ``no_verdict``: the text was neither (reported, never guessed)."""

    kind: VerdictKind
    text: str
    value: float | None = None
    bin: int | None = None
