"""The orchestrator's task table on disk, so that it survives a crash of the orchestrator.

One SQLite database (the standard library's ``sqlite3``, WAL mode) beside the run folders,
``<home>/runs/tasks.sqlite3``. A task's row is its ``TaskStatus`` as JSON, written when the task is created and
on each event that changes what the status shows (``PERSISTED_EVENTS``: not the 20 Hz verdicts, so the critic value
read back after a crash may be a moment old).

A restarted orchestrator reads the rows back with ``TaskStore.recover``: a task that was not over when the process
died is now ``interrupted``, ended at its trace's last write. Its run folder keeps what the crash left: the trace
(``trace.jsonl`` is written a line at a time, so it holds every record up to the crash), no ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sqlite3
import time
from pathlib import Path
from typing import Any

from orchestrator.scheduler import Mode
from orchestrator.tasks import TaskStatus

log = logging.getLogger(__name__)

STORE_NAME = "tasks.sqlite3"
# Events after which the row is written again: they change the state, subtask, epoch, counts or reason of the
# status, or follow such a change (a chunk follows each new subtask). About one a second in an episode.
PERSISTED_EVENTS = frozenset({"task", "episode_start", "episode_end", "brain", "trigger", "flush", "chunk",
                              "reset_done", "hold", "resume"})
INTERRUPTED_REASON = "the orchestrator stopped while this task ran (it crashed or was killed)"


class TaskStore:
    """The tasks of every run of the orchestrator at one home. Used from the orchestrator's event-loop thread."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._db = sqlite3.connect(path, isolation_level=None)  # autocommit: each save is its own transaction
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # with WAL: a commit survives the process, not a power cut
        self._db.execute("CREATE TABLE IF NOT EXISTS tasks (id TEXT PRIMARY KEY, created REAL NOT NULL, "
                         "status TEXT NOT NULL)")

    def save(self, status: TaskStatus) -> None:
        """Write ``status`` as its task's row (created on first save)."""
        self._db.execute("INSERT INTO tasks (id, created, status) VALUES (?, ?, ?) "
                         "ON CONFLICT (id) DO UPDATE SET status = excluded.status",
                         (status.id, time.time(), json.dumps(dataclasses.asdict(status))))

    def recover(self, keep: int) -> list[TaskStatus]:
        """The newest ``keep`` tasks, newest first; those that were not over are marked ``interrupted`` (and saved).
        Older rows are deleted (their run folders stay)."""
        rows = self._db.execute("SELECT id, status FROM tasks ORDER BY created DESC, id DESC").fetchall()
        tasks = [_status(json.loads(status)) for _, status in rows[:keep]]
        for status in tasks:
            if not status.done:
                log.warning("task %s was %s when the orchestrator stopped: it is interrupted (trace in %s)", status.id,
                            status.state, status.run_dir)
                status.state = "interrupted"
                status.reason = INTERRUPTED_REASON
                status.ended_at = _last_write(status)
                self.save(status)
        self._db.executemany("DELETE FROM tasks WHERE id = ?", [(task_id,) for task_id, _ in rows[keep:]])
        return tasks

    def close(self) -> None:
        self._db.close()


def _status(fields: dict[str, Any]) -> TaskStatus:
    fields["mode"] = Mode(fields["mode"])
    return TaskStatus(**fields)


def _last_write(status: TaskStatus) -> float | None:
    """When the task's trace was last written (the crash, within a moment), else when it started."""
    trace = Path(status.run_dir) / "trace.jsonl" if status.run_dir else None
    if trace is not None and trace.exists():
        return trace.stat().st_mtime
    return status.started_at
