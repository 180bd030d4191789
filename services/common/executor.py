"""A one-thread executor for a server's blocking model calls.

Each model server runs its backend on exactly one worker thread, so backends need no locking and the event
loop stays free for health checks. Unlike ``ThreadPoolExecutor``, the worker is a daemon thread that the
interpreter does not join at exit: a model call still running when SIGTERM arrives cannot hold the process
past its 1 s stop budget.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any


class WorkerThread(Executor):
    """Runs submitted calls one at a time, in order, on a single daemon thread."""

    def __init__(self, name: str = "model-worker") -> None:
        self._queue: queue.SimpleQueue[tuple[Future[Any], Callable[..., Any], tuple, dict] | None] = (
            queue.SimpleQueue())
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        """Queue ``fn(*args, **kwargs)``; ``RuntimeError`` after ``shutdown``."""
        with self._lock:
            if self._closed:
                raise RuntimeError("worker thread is shut down")
            future: Future[Any] = Future()
            self._queue.put((future, fn, args, kwargs))
            return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Stop accepting calls; optionally cancel queued ones and wait for the running one."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if cancel_futures:
                while True:
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if item is not None:
                        item[0].cancel()
            self._queue.put(None)
        if wait:
            self._thread.join()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, fn, args, kwargs = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = fn(*args, **kwargs)
            except BaseException as e:  # handed to the awaiting coroutine, which maps it to a status code
                future.set_exception(e)
            else:
                future.set_result(result)
