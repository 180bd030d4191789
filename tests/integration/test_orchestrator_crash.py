"""The orchestrator's task table and run folders survive its crash.

The real stack (``trisystem.launcher.Stack``: oracle Brain and Critic, scripted Cerebellum, orchestrator, twin
agent) on free loopback ports; the orchestrator's process is killed with SIGKILL in the middle of an episode and
started again on the same home.
"""

from __future__ import annotations

import json
import secrets
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from orchestrator.store import STORE_NAME
from trisystem.launcher import Stack, StackConfig, free_ports, http_json, robot_connected
from trisystem.run import start_task, wait_task


def _until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _trace(run_dir: Path) -> list[dict]:
    """Every record of the trace; each line must be whole JSON."""
    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]


def _task(config: StackConfig, task_id: str) -> dict:
    status, task = http_json("GET", f"{config.http_url}/api/tasks/{task_id}")
    assert status == 200, task
    return task


def test_a_task_running_when_the_orchestrator_is_killed_reads_interrupted_with_its_trace(tmp_path: Path) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                         critic_port=critic, critic_backend="oracle", home=tmp_path, health_timeout_s=120)
    token = secrets.token_urlsafe(24)
    with Stack(config, token) as stack:
        stack.start()
        stack.wait_ready()
        # One task that ended before the crash...
        stopped = start_task(config, token, scenario="ordered", mode="tri", seed=0, time_limit_s=60)
        _until(lambda: _task(config, stopped)["current_subtask"], 60, "the first task's first subtask")
        # The stop answers once the run folder is written (video and timeline: seconds on a busy machine).
        assert http_json("POST", f"{config.http_url}/api/tasks/{stopped}/stop", token=token, timeout=60)[0] == 200
        before = wait_task(config, stopped, timeout_s=30)
        # ... and one that runs when the orchestrator is killed.
        running = start_task(config, token, scenario="fallen", mode="tri", seed=1, time_limit_s=120)
        run_dir = Path(_task(config, running)["run_dir"])
        _until(lambda: sum(r["type"] == "chunk" for r in _trace(run_dir)) >= 3, 60, "chunks of the running task")
        assert _task(config, running)["state"] in ("running", "degraded")  # degraded: a server slow on a busy machine
        stack.kill("orchestrator")  # SIGKILL
        trace = _trace(run_dir)
        types = [r["type"] for r in trace]
        assert types[:2] == ["task", "episode_start"] and {"brain", "chunk", "verdict"} <= set(types)
        assert not (run_dir / "summary.json").exists()
        assert (tmp_path / "runs" / STORE_NAME).exists()

        stack.restart("orchestrator")
        task = _task(config, running)
        assert task["state"] == "interrupted" and task["done"], task
        assert "crashed or was killed" in task["reason"]
        assert task["run_dir"] == str(run_dir) and task["current_subtask"] and task["brain_calls"]
        assert task["started_at"] <= task["ended_at"] <= time.time()
        assert _trace(run_dir) == trace  # intact: every record up to the crash, nothing rewritten
        status, listed = http_json("GET", f"{config.http_url}/api/tasks")
        assert status == 200 and [t["id"] for t in listed] == [running, stopped]
        after = _task(config, stopped)
        assert after["state"] == "stopped" and after["ended_at"] == before["ended_at"]

        # The restarted orchestrator runs tasks as before: the agent has redialled.
        _until(lambda: robot_connected(config), 30, "the agent to redial")
        fresh = start_task(config, token, scenario="ordered", mode="tri", seed=2, time_limit_s=60)
        _until(lambda: _task(config, fresh)["current_subtask"], 60, "the new task's first subtask")
        http_json("POST", f"{config.http_url}/api/tasks/{fresh}/stop", token=token, timeout=60)
        assert wait_task(config, fresh, timeout_s=30)["state"] == "stopped"

    # The table is a WAL-mode SQLite database a tool can read.
    with sqlite3.connect(tmp_path / "runs" / STORE_NAME) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        states = dict(db.execute("SELECT id, json_extract(status, '$.state') FROM tasks").fetchall())
    assert states == {stopped: "stopped", running: "interrupted", fresh: "stopped"}
