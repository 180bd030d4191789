"""The confirmation of ``<aci>`` verdicts before an accident preemption: an extension of Algorithm 1's l.8.

The paper preempts on the first ``<aci>``. A learned Critic gives many single false ``<aci>`` ticks, and a real
accident seen by it often flickers (``<aci>``, a few progress ticks, ``<aci>`` again). The gate passes an ``<aci>``
tick once ``confirm`` of the last ``window`` ticks were ``<aci>``; ``confirm`` 1 is the letter of the paper. For the
same reason an ``<aci>`` run is over only once ``rearm`` ticks in a row were not ``<aci>`` (``quiet``): until then the
scheduler holds an accident trigger that fired instead of firing it again on the run's next flicker. The scheduler
runs one gate per episode (cleared at every trigger); the Critic's offline metrics run the same gate over recorded
verdicts, so that they count what the runtime would do.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

ACI_CONFIRM = 2  # <aci> ticks needed ...
ACI_WINDOW = 5  # ... among this many latest critic ticks (250 ms at 20 Hz)
ACI_REARM = 5  # critic ticks in a row without <aci> that end an <aci> run


@dataclass(frozen=True)
class GateConfig:
    """``confirm`` of the last ``window`` ticks must be ``<aci>``; ``rearm`` ticks without one end an ``<aci>`` run."""

    confirm: int = ACI_CONFIRM
    window: int = ACI_WINDOW
    rearm: int = ACI_REARM

    def __post_init__(self) -> None:
        for name, n in (("aci_confirm", self.confirm), ("aci_window", self.window), ("aci_rearm", self.rearm)):
            if int(n) != n or n < 1:
                raise ValueError(f"{name}: {n} must be a whole number of critic ticks >= 1")
        if self.confirm > self.window:
            raise ValueError(f"aci_confirm {self.confirm} cannot exceed aci_window {self.window}")


class AciGate:
    """The recent ticks of one verdict stream."""

    def __init__(self, config: GateConfig = GateConfig()) -> None:
        self.config = config
        self._recent: deque[bool] = deque(maxlen=config.window)
        self._calm = 0  # ticks in a row without <aci>

    def tick(self, aci: bool) -> bool:
        """Record one critic tick (``aci``: the verdict was ``<aci>``); whether it is a confirmed ``<aci>``."""
        self._recent.append(aci)
        self._calm = 0 if aci else self._calm + 1
        return aci and sum(self._recent) >= self.config.confirm

    @property
    def quiet(self) -> bool:
        """The last ``rearm`` ticks since the gate was cleared said no ``<aci>``: an ``<aci>`` run is over."""
        return self._calm >= self.config.rearm

    def clear(self) -> None:
        """Forget the recent ticks (a trigger fired: the next question starts afresh)."""
        self._recent.clear()
        self._calm = 0
