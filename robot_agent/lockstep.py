"""The agent's side of the simulated clock (docs/architecture.md, "Clocks"): the word that lets one tick run.

A lockstep agent executes control tick t of an episode only once the orchestrator has sent ``Step{tick: t}``, which
it does after it has the observation of tick t and has resolved every model answer due by then. So the twin
advances by exactly one control period per word, however long the models, the network or a loaded machine take.
"""

from __future__ import annotations

import threading


class StepGate:
    """Which tick runs next and whether the orchestrator has allowed it.

    The link thread calls ``grant`` (a ``Step`` arrived) and ``wake`` (a robot command was queued); the execute
    thread calls ``wait``, ``advance`` and ``restart``.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._tick = 0  # the next tick of the episode to execute; also how many have run
        self._granted = -1  # the highest tick the orchestrator has allowed
        self._woken = False

    @property
    def tick(self) -> int:
        """Ticks executed in this episode (the number of the next one)."""
        with self._cond:
            return self._tick

    def restart(self) -> None:
        """A new episode: tick 0, nothing allowed yet."""
        with self._cond:
            self._tick, self._granted = 0, -1

    def grant(self, tick: int) -> None:
        """The orchestrator allows tick ``tick``."""
        with self._cond:
            self._granted = max(self._granted, int(tick))
            self._cond.notify_all()

    def wake(self) -> None:
        """End a ``wait`` early (a reset or a new episode is waiting to run)."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    def wait(self, timeout: float) -> bool:
        """Block until the next tick is allowed, ``wake`` or ``timeout``; returns whether the tick may run."""
        with self._cond:
            self._cond.wait_for(lambda: self._granted >= self._tick or self._woken, timeout)
            self._woken = False
            return self._granted >= self._tick

    def advance(self) -> None:
        """The allowed tick has run."""
        with self._cond:
            self._tick += 1
