"""The task store: rows written as tasks change, read back after a crash with the unfinished ones interrupted."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

from orchestrator.scheduler import Mode
from orchestrator.store import INTERRUPTED_REASON, TaskStore
from orchestrator.tasks import TaskStatus


def _status(task_id: str, state: str, run_dir: Path | None = None, **fields: object) -> TaskStatus:
    return TaskStatus(id=task_id, robot="twin-0", instruction="arrange", mode=Mode.DUAL, scenario="fallen", seed=3,
                      state=state, run_dir=str(run_dir) if run_dir else None, started_at=100.0, **fields)


def test_recover_marks_unfinished_tasks_interrupted_and_keeps_the_rest(tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "b"
    run_dir.mkdir(parents=True)
    (run_dir / "trace.jsonl").write_text('{"type":"task"}\n')
    path = tmp_path / "runs" / "tasks.sqlite3"
    store = TaskStore(path)
    store.save(_status("a", "succeeded", ended_at=150.0, brain_calls={"start": 1}))
    time.sleep(0.01)
    running = _status("b", "pending", run_dir, events=[{"type": "brain", "seq": 1, "value": float("nan")}])
    store.save(running)
    running.state = "running"
    running.current_subtask = "place the large bowl"
    store.save(running)  # the same row, written again
    store.save(_status("c", "degraded", ended_at=170.0))  # ran out of time while degraded: over
    store.save(_status("d", "degraded"))  # a server was failing when the orchestrator died: not over
    store.close()  # as after a crash: nothing else was written

    again = TaskStore(path)
    tasks = {t.id: t for t in again.recover(keep=10)}
    assert [t.id for t in again.recover(keep=10)] == ["d", "c", "b", "a"]  # newest first
    assert tasks["a"].state == "succeeded" and tasks["a"].brain_calls == {"start": 1} and tasks["a"].mode is Mode.DUAL
    assert tasks["b"].state == "interrupted" and tasks["b"].done and tasks["b"].reason == INTERRUPTED_REASON
    assert tasks["b"].current_subtask == "place the large bowl"
    assert tasks["b"].ended_at == (run_dir / "trace.jsonl").stat().st_mtime
    assert tasks["b"].events[0]["type"] == "brain"
    assert tasks["c"].state == "degraded" and tasks["d"].state == "interrupted" and tasks["d"].ended_at == 100.0
    assert [t.id for t in again.recover(keep=2)] == ["d", "c"]
    again.close()
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert sorted(r[0] for r in db.execute("SELECT id FROM tasks")) == ["c", "d"]  # older rows deleted
