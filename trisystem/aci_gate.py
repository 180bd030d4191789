"""The confirmation of ``<aci>`` verdicts before an accident preemption: an extension of Algorithm 1's l.8.

The paper preempts on the first ``<aci>``. A learned Critic gives many single false ``<aci>`` ticks, and a real
accident seen by it often flickers (``<aci>``, a few progress ticks, ``<aci>`` again). The gate passes an ``<aci>``
tick once ``confirm`` of the last ``window`` ticks were ``<aci>``; ``confirm`` 1 is the letter of the paper. The
scheduler runs one gate per episode (cleared at every trigger); the Critic's offline metrics run the same gate over
recorded verdicts, so that they count what the runtime would do.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

ACI_CONFIRM = 2  # <aci> ticks needed ...
ACI_WINDOW = 5  # ... among this many latest critic ticks (250 ms at 20 Hz)


@dataclass(frozen=True)
class GateConfig:
    """``confirm`` of the last ``window`` ticks must be ``<aci>``."""

    confirm: int = ACI_CONFIRM
    window: int = ACI_WINDOW

    def __post_init__(self) -> None:
        for name, n in (("aci_confirm", self.confirm), ("aci_window", self.window)):
            if int(n) != n or n < 1:
                raise ValueError(f"{name}: {n} must be a whole number of critic ticks >= 1")
        if self.confirm > self.window:
            raise ValueError(f"aci_confirm {self.confirm} cannot exceed aci_window {self.window}")


class AciGate:
    """The recent ticks of one verdict stream."""

    def __init__(self, config: GateConfig = GateConfig()) -> None:
        self.config = config
        self._recent: deque[bool] = deque(maxlen=config.window)

    def tick(self, aci: bool) -> bool:
        """Record one critic tick (``aci``: the verdict was ``<aci>``); whether it is a confirmed ``<aci>``."""
        self._recent.append(aci)
        return aci and sum(self._recent) >= self.config.confirm

    def clear(self) -> None:
        """Forget the recent ticks (a trigger fired: the next question starts afresh)."""
        self._recent.clear()
