"""The Critic loop's rate cap: at most ``rate_hz`` starts a second on average, with a short burst allowed, so a
start that load delayed is caught up instead of pushing every later one back (the generic cell rate algorithm)."""

from __future__ import annotations


class Pacer:
    """Starts at most ``rate_hz`` a second over any window, at most ``burst`` of them back to back.

    A cap that only spaces starts ``1 / rate_hz`` apart cannot catch up: with frames arriving at that same rate,
    every delay (a slow call, a busy event loop) is kept, the delays add up, and once they reach a frame period a
    frame is never judged. Measured before this: 2 of 409 frames of a 20 Hz episode skipped while each call took
    21-27 ms of its 50 ms.
    """

    def __init__(self, rate_hz: float, burst: int = 2) -> None:
        if rate_hz <= 0 or burst < 1:
            raise ValueError(f"need rate_hz > 0 and burst >= 1, got {rate_hz} and {burst}")
        self.period = 1.0 / rate_hz
        self._slack = (burst - 1) * self.period
        self._due = float("-inf")  # the theoretical time of the next start at the steady rate

    def wait_s(self, now: float) -> float:
        """Seconds from ``now`` until a start is allowed (0: at once)."""
        return max(0.0, self._due - self._slack - now)

    def start(self, now: float) -> None:
        """A start happened at ``now``."""
        self._due = max(self._due, now) + self.period
