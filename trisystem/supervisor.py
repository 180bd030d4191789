"""Supervision of the local stack by ``trisystem up``: a child that exits is started again, with backoff.

``Supervisor.poll()`` is called from the launcher's main loop (children die with the thread that spawned them, see
``trisystem.launcher.die_with_parent``). A child that exits is restarted after ``initial_s``; one that exits again
before it ran ``stable_s`` waits twice as long as the time before, up to ``max_s``, so a child that cannot start
does not spin. ``stable_s`` is 10 s, Docker's rule for its restart policies (the compose deployment's): a child that
served that long was no crash loop, and a server killed once a minute comes back after ``initial_s`` each time.
Each exit and restart is reported through ``say`` and counted in ``restarts``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from trisystem.launcher import Stack


@dataclass(frozen=True)
class RestartPolicy:
    """How long to wait before starting an exited child again. Seconds."""

    initial_s: float = 0.5
    max_s: float = 30.0
    stable_s: float = 10.0  # a child that ran this long before it exited starts again after initial_s

    def __post_init__(self) -> None:
        if not 0 < self.initial_s <= self.max_s or self.stable_s <= 0:
            raise ValueError(f"need 0 < initial_s <= max_s and stable_s > 0, got {self}")


class Supervisor:
    """Restarts the exited children of a running ``Stack``; ``restarts`` counts them by child name."""

    def __init__(self, stack: Stack, policy: RestartPolicy | None = None,
                 say: Callable[[str], None] = print) -> None:
        self.stack = stack
        self.policy = policy or RestartPolicy()
        self.say = say
        self.restarts: dict[str, int] = {ch.name: 0 for ch in stack.children}
        now = time.monotonic()
        self._started = {ch.name: now for ch in stack.children}  # when each child was last started
        self._backoff = {ch.name: 0.0 for ch in stack.children}  # the wait before its last restart
        self._due: dict[str, float] = {}  # exited children -> when to start them again

    def poll(self) -> None:
        """Notice children that exited and start those whose wait is over."""
        now = time.monotonic()
        for ch in self.stack.dead():
            name = ch.name
            if name not in self._due:
                ran = now - self._started[name]
                wait = (self.policy.initial_s if ran >= self.policy.stable_s or not self._backoff[name]
                        else min(self.policy.max_s, 2 * self._backoff[name]))
                self._backoff[name] = wait
                self._due[name] = now + wait
                assert ch.process is not None
                self.say(f"{name} exited with code {ch.process.returncode} after {ran:.1f} s; restarting it in "
                         f"{wait:.1f} s (log {ch.log})")
            elif now >= self._due[name]:
                del self._due[name]
                started = self.stack.respawn(name)
                self._started[name] = now
                self.restarts[name] += 1
                assert started.process is not None
                self.say(f"{name} restarted (restart {self.restarts[name]}, pid {started.process.pid})")

    def summary(self) -> str:
        """The restarts so far, for the last line of ``trisystem up``: e.g. ``cerebellum 2``, or ``none``."""
        return ", ".join(f"{name} {n}" for name, n in self.restarts.items() if n) or "none"
