"""A small in-process publish/subscribe hub for task events (server-sent events of the control panel)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any

Event = dict[str, Any]


class EventHub:
    """Fan-out of event dicts to any number of subscribers. A subscriber that falls behind loses its oldest
    events (at most ``queue_size`` wait for it); publishing never blocks and never fails."""

    def __init__(self, queue_size: int = 1000) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.queue_size = queue_size
        self._queues: dict[asyncio.Queue[Event | None], str | None] = {}  # queue -> the task it follows
        self._listeners: list[Callable[[Event], None]] = []

    @property
    def subscribers(self) -> int:
        return len(self._queues)

    def listen(self, listener: Callable[[Event], None]) -> None:
        """Call ``listener`` with every event as it is published (in ``publish``: it must be quick)."""
        self._listeners.append(listener)

    def publish(self, event: Event) -> None:
        """Hand ``event`` to every listener, and to every subscriber that follows its task (or all tasks)."""
        for listener in self._listeners:
            listener(event)
        for q, task_id in self._queues.items():
            if task_id is not None and event.get("task") != task_id:
                continue
            if q.qsize() >= self.queue_size:
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
            q.put_nowait(event)

    def close(self) -> None:
        """End every subscription (at shutdown)."""
        for q in self._queues:
            q.put_nowait(None)  # the queue keeps one place free for this

    async def subscribe(self, task_id: str | None = None,
                        backlog: Callable[[], Iterable[Event]] | None = None) -> AsyncIterator[Event]:
        """Events as they are published (of one task if ``task_id`` is given), until the hub closes.

        ``backlog`` gives events published before: they come first. It is read in the same step that registers the
        subscription, so an event is either in the backlog or in the queue, never in both and never in neither.
        """
        q: asyncio.Queue[Event | None] = asyncio.Queue(maxsize=self.queue_size + 1)
        self._queues[q] = task_id
        earlier = list(backlog()) if backlog is not None else []
        try:
            for kept in earlier:
                yield kept
            while True:
                event = await q.get()
                if event is None:
                    return
                yield event
        finally:
            self._queues.pop(q, None)
