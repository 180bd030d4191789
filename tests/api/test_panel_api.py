"""The control panel's REST API on the real stack: start -> running -> stop, 401 / 404 / 409 / 422, SSE, the
camera frame, and a bounded schemathesis run over the published OpenAPI that finds no 500. The checks that need no
robot (validation, token, CORS, static files) are in ``test_panel_routes.py``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from orchestrator.tasks import TERMINAL_STATES


@pytest.fixture(scope="module")
def client(panel) -> httpx.Client:
    with httpx.Client(base_url=panel.url, timeout=10.0) as c:
        yield c


def wait_for(client: httpx.Client, task_id: str, predicate, timeout: float = 60.0) -> dict:
    """Poll the task until ``predicate(task)``; the task."""
    deadline = time.monotonic() + timeout
    while True:
        reply = client.get(f"/api/tasks/{task_id}")
        assert reply.status_code == 200, reply.text
        task = reply.json()
        if predicate(task):
            return task
        assert not task["done"], f"task {task_id} ended ({task['state']}: {task['reason']})"
        assert time.monotonic() < deadline, f"task {task_id} never matched; last status {task}"
        time.sleep(0.2)


def errors(reply: httpx.Response) -> dict[str, str]:
    """A 422's validation errors, field path -> message."""
    return {".".join(str(p) for p in e["loc"][1:]): e["msg"] for e in reply.json()["detail"]}


def test_health_robots_and_openapi(client, panel):
    assert client.get("/api/health").json()["status"] == "ok"
    robots = client.get("/api/robots").json()
    (robot,) = [r for r in robots if r["id"] == panel.robot]
    assert "cam_high" in robot["cameras"] and robot["action_dim"] == 14
    spec = client.get("/openapi.json").json()
    for path in ("/api/tasks", "/api/tasks/{task_id}", "/api/tasks/{task_id}/stop", "/api/robots", "/api/health",
                 "/api/robots/{robot}/frame.jpg", "/api/tasks/{task_id}/events"):
        assert path in spec["paths"], path
    assert spec["paths"]["/api/tasks"]["post"]["security"] == [{"HTTPBearer": []}]
    assert "security" not in spec["paths"]["/api/tasks"]["get"]
    assert client.get("/").headers["content-type"].startswith("text/html")


def test_a_start_without_the_token_starts_nothing(client, panel):
    reply = client.post("/api/tasks", json={"robot": panel.robot, "scenario": "ordered"})
    assert reply.status_code == 401 and reply.headers["www-authenticate"].startswith("Bearer")
    assert not [t for t in client.get("/api/tasks").json() if not t["done"]]


def test_a_malformed_start_gets_422_on_the_running_server(client, panel):
    reply = client.post("/api/tasks", json={"robot": panel.robot, "mode": "quad"}, headers=panel.auth)
    assert reply.status_code == 422 and "mode" in errors(reply)


def test_unknown_ids_get_404(client, panel):
    assert client.get("/api/tasks/no-such-task").status_code == 404
    assert client.post("/api/tasks/no-such-task/stop", headers=panel.auth).status_code == 404
    assert client.get("/api/robots/no-such-robot/frame.jpg").status_code == 404
    reply = client.post("/api/tasks", json={"robot": "no-such-robot"}, headers=panel.auth)
    assert reply.status_code == 404 and "no-such-robot" in reply.json()["detail"]


def read_events(client: httpx.Client, task_id: str, want: int, timeout: float = 20.0, **params) -> list[dict]:
    """The first ``want`` server-sent events of a task; each SSE id is checked against the event's seq."""
    events: list[dict] = []
    fields: dict[str, str] = {}
    with client.stream("GET", f"/api/tasks/{task_id}/events", params=params, timeout=timeout) as reply:
        assert reply.status_code == 200 and reply.headers["content-type"].startswith("text/event-stream")
        for line in reply.iter_lines():
            if line:
                name, _, value = line.partition(":")
                fields[name] = value.strip()
                continue
            if "data" in fields:  # a blank line ends an event
                events.append(json.loads(fields["data"]))
                assert events[-1]["seq"] == int(fields["id"]), fields
                if len(events) >= want:
                    break
            fields = {}
    return events


def test_start_running_busy_stop(client, panel):
    body = {"robot": panel.robot, "mode": "tri", "scenario": "ordered", "seed": 1}
    reply = client.post("/api/tasks", json=body, headers=panel.auth)
    assert reply.status_code == 201, reply.text
    task_id = reply.json()["id"]
    try:
        task = wait_for(client, task_id, lambda t: t["state"] == "running" and t["critic_value"] is not None)
        assert task["robot"] == panel.robot and task["mode"] == "tri" and task["scenario"] == "ordered"
        assert task["current_subtask"] and task["brain_calls"].get("start") == 1
        assert task_id in [t["id"] for t in client.get("/api/tasks").json()]

        busy = client.post("/api/tasks", json=body, headers=panel.auth)
        assert busy.status_code == 409, busy.text
        assert panel.robot in busy.json()["detail"]

        events = read_events(client, task_id, want=5)
        assert {e["task"] for e in events} == {task_id}
        assert "verdict" in {e["type"] for e in events}
        # Resuming from a snapshot: the kept events after it come first, in order, then the live ones.
        kept = [e["seq"] for e in task["events"]]
        assert kept == sorted(kept) and kept[0] == 1, kept
        resumed = read_events(client, task_id, want=len(kept) + 3, after=kept[0])
        seqs = [e["seq"] for e in resumed]
        assert seqs[:len(kept) - 1] == kept[1:] and seqs == sorted(set(seqs)), seqs
        assert client.get(f"/api/tasks/{task_id}/events", params={"after": -1}).status_code == 422

        frame = client.get(f"/api/robots/{panel.robot}/frame.jpg")
        assert frame.status_code == 200 and frame.headers["content-type"] == "image/jpeg"
        assert frame.content[:2] == b"\xff\xd8", "not a JPEG"
    finally:
        stopped = client.post(f"/api/tasks/{task_id}/stop", headers=panel.auth)
    assert stopped.status_code == 200, stopped.text
    final = wait_for(client, task_id, lambda t: t["done"], timeout=20)
    assert final["state"] == "stopped" and final["state"] in TERMINAL_STATES
    assert final["ended_at"] >= final["started_at"]
    # Stopping again returns the finished task as it is; the robot is free for the next task.
    assert client.post(f"/api/tasks/{task_id}/stop", headers=panel.auth).json()["state"] == "stopped"
    assert next(r for r in client.get("/api/robots").json() if r["id"] == panel.robot)["task"] is None


def test_schemathesis_finds_no_server_error(panel):
    # The CLI, bounded: 25 examples per operation and phase, authenticated so that the mutating endpoints get past
    # the token check and their bodies are really validated. (Its pytest plugin does not run under pytest 9.)
    st = Path(sys.executable).with_name("st")
    command = [str(st), "run", f"{panel.url}/openapi.json", "--checks", "not_a_server_error", "--max-examples", "25",
               "--seed", "0", "--request-timeout", "10", "--header", f"Authorization: Bearer {panel.token}"]
    t0 = time.monotonic()
    out = subprocess.run(command, capture_output=True, text=True, timeout=120, env={**os.environ, "NO_COLOR": "1"})
    took = time.monotonic() - t0
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert re.search(r"\d+ generated, \d+ passed", out.stdout), out.stdout[-3000:]
    assert took < 60, f"the schemathesis run took {took:.0f} s"
