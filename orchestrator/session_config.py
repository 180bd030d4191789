"""How an episode is timed (``SessionConfig``): its limits, the chunk requests, the Critic's rate, retries, and the
settings of the simulated clock and of the evaluator's end rule."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Charge = Literal["zero", "measured"]
CHARGES: tuple[Charge, ...] = ("zero", "measured")


@dataclass(frozen=True)
class SessionConfig:
    """Timing of an episode. Seconds unless named otherwise; with a lockstep agent (the simulated clock,
    ``orchestrator.lockstep``) the time limit counts simulated seconds."""

    time_limit_s: float = 300.0
    low_water: int = 10  # request a chunk when the agent holds fewer actions than this
    horizon: int = 0  # chunk length H asked of the Cerebellum; 0 is the server's default
    critic_hz: float = 20.0  # the critic loop's top rate on average (it runs slower when the Critic is slower)
    start_timeout_s: float = 60.0  # StartEpisode -> EPISODE_STARTED
    reset_timeout_s: float = 30.0  # ResetRobot -> RESET_DONE
    backoff_initial_s: float = 0.2
    backoff_max_s: float = 2.0
    events_kept: int = 200  # recent events in TaskStatus.events
    record_every: int = 1  # keep every n-th head frame for the video
    # The simulated clock: the Critic judges every n-th control tick's frame; a Brain or Cerebellum answer costs
    # no ticks ("zero") or its measured model time ("measured", which makes the trace depend on the machine).
    critic_every: int = 1
    charge: Charge = "zero"
    # The evaluator's end rule (evaluation only; None: off): end the episode once the twin has shown the task done
    # for this many seconds of its time. It reads the twin's account, as the trace's twin records do; no model
    # decision reads it.
    end_after_success_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("time_limit_s", "critic_hz", "start_timeout_s", "reset_timeout_s", "backoff_initial_s",
                     "backoff_max_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.low_water < 1 or self.horizon < 0 or self.events_kept < 1 or self.record_every < 1:
            raise ValueError("low_water, events_kept and record_every must be >= 1 and horizon >= 0")
        if int(self.critic_every) != self.critic_every or self.critic_every < 1:
            raise ValueError(f"critic_every must be a whole number of ticks >= 1, got {self.critic_every}")
        if self.charge not in CHARGES:
            raise ValueError(f"charge must be one of {CHARGES}, got {self.charge!r}")
        if self.end_after_success_s is not None and not self.end_after_success_s >= 0:
            raise ValueError(f"end_after_success_s must be >= 0 s, got {self.end_after_success_s}")
