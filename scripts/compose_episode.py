"""Drive one twin episode through a running stack's REST API and check Prometheus saw its Brain calls.

Used by scripts/compose-test.sh against the containers, but it only needs the URLs, so it works against any stack:

    python3 scripts/compose_episode.py --token-file docker/secrets/trisystem_token --scenario ordered --seed 0

Steps: wait for the robot agent to connect (GET /api/robots), start a task (POST /api/tasks with the bearer token),
poll GET /api/tasks/{id} until it is done, then query Prometheus until
``sum by (reason) (trisystem_brain_calls_total)`` equals the task's Brain calls by reason, and read which backend
each model server runs (``trisystem_server_info``). Prints the figures and writes them as JSON with ``--json``.
Exit 0 only when the episode succeeded, the counters match and (``--critic-backend``) the Critic is the one named.
Standard library only: it runs with the host's python3, outside the project's venv.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BRAIN_QUERY = "sum by (reason) (trisystem_brain_calls_total)"
BACKEND_QUERY = "trisystem_server_info"


@dataclass(frozen=True)
class Stack:
    """Where the stack answers."""

    api: str
    prometheus: str
    token: str


def request(url: str, token: str | None = None, body: dict[str, Any] | None = None,
            timeout_s: float = 10.0) -> Any:
    """One JSON request; ``RuntimeError`` with the server's answer on a non-2xx status."""
    headers = {"Accept": "application/json"}
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, headers=headers, method="POST" if body is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as reply:
            return json.loads(reply.read() or b"null")
    except urllib.error.HTTPError as e:
        raise RuntimeError(f"{req.method} {url}: HTTP {e.code}: {e.read().decode(errors='replace')}") from e


def wait_for_robot(stack: Stack, robot: str, timeout_s: float) -> float:
    """Seconds until ``robot`` is connected; ``TimeoutError`` otherwise."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        try:
            if any(r["id"] == robot for r in request(f"{stack.api}/api/robots")):
                return time.monotonic() - start
        except (OSError, RuntimeError):
            pass  # the orchestrator may still be binding; retried until the deadline
        time.sleep(1.0)
    raise TimeoutError(f"robot {robot!r} did not connect to {stack.api} within {timeout_s:.0f} s")


def run_task(stack: Stack, robot: str, scenario: str, seed: int, mode: str, timeout_s: float) -> dict[str, Any]:
    """Start a task and poll it until it is done; the final task snapshot, with its wall time added."""
    created = request(f"{stack.api}/api/tasks", token=stack.token,
                      body={"robot": robot, "scenario": scenario, "seed": seed, "mode": mode})
    task_id = created["id"]
    start = time.monotonic()
    last_subtask = None
    while True:
        task = request(f"{stack.api}/api/tasks/{urllib.parse.quote(task_id)}")
        if task["current_subtask"] != last_subtask:
            last_subtask = task["current_subtask"]
            print(f"compose_episode: t={time.monotonic() - start:6.1f} s  {task['state']:<9} {last_subtask}",
                  flush=True)
        if task["done"]:
            task["wall_s"] = round(time.monotonic() - start, 1)
            return task
        if time.monotonic() - start > timeout_s:
            request(f"{stack.api}/api/tasks/{urllib.parse.quote(task_id)}/stop", token=stack.token, body={})
            raise TimeoutError(f"task {task_id} not done after {timeout_s:.0f} s (stopped it)")
        time.sleep(2.0)


def prometheus_query(stack: Stack, query: str) -> list[dict[str, Any]]:
    """The result vector of an instant PromQL query."""
    reply = request(f"{stack.prometheus}/api/v1/query?" + urllib.parse.urlencode({"query": query}))
    if reply.get("status") != "success":
        raise RuntimeError(f"Prometheus query {query!r} failed: {reply}")
    return list(reply["data"]["result"])


def prometheus_brain_calls(stack: Stack) -> dict[str, int]:
    """Brain calls by reason as Prometheus has scraped them."""
    return {r["metric"].get("reason", ""): int(float(r["value"][1])) for r in prometheus_query(stack, BRAIN_QUERY)}


def serving_backends(stack: Stack) -> dict[str, str]:
    """Service -> the backend its model server runs, from ``trisystem_server_info``."""
    return {r["metric"]["service"]: r["metric"]["backend"] for r in prometheus_query(stack, BACKEND_QUERY)}


def wait_for_counters(stack: Stack, expected: dict[str, int], timeout_s: float) -> dict[str, int]:
    """Poll Prometheus until its Brain-call counters equal ``expected`` (non-zero reasons); the last seen values."""
    want = {k: v for k, v in expected.items() if v}
    start = time.monotonic()
    seen: dict[str, int] = {}
    while time.monotonic() - start < timeout_s:
        try:
            seen = {k: v for k, v in prometheus_brain_calls(stack).items() if v}
        except (OSError, RuntimeError) as e:
            print(f"compose_episode: Prometheus not answering yet: {e}", flush=True)
        if seen == want:
            return seen
        time.sleep(2.0)
    return seen


def main(argv: list[str] | None = None) -> int:
    """Run the episode check; exit status 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--api", default="http://127.0.0.1:8700", help="orchestrator HTTP base URL")
    parser.add_argument("--prometheus", default="http://127.0.0.1:9090", help="Prometheus base URL")
    parser.add_argument("--token-file", type=Path, required=True, help="the control-panel bearer token")
    parser.add_argument("--robot", default="twin-0")
    parser.add_argument("--scenario", default="ordered")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", default="tri", choices=("tri", "dual", "single"))
    parser.add_argument("--connect-timeout", type=float, default=120.0, help="seconds for the agent to connect")
    parser.add_argument("--task-timeout", type=float, default=900.0, help="seconds for the episode")
    parser.add_argument("--scrape-timeout", type=float, default=60.0, help="seconds for Prometheus to catch up")
    parser.add_argument("--critic-backend", default=None, help="fail unless the Critic server runs this backend")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    token = args.token_file.read_text().strip()
    if not token:
        parser.error(f"{args.token_file} is empty")
    stack = Stack(api=args.api.rstrip("/"), prometheus=args.prometheus.rstrip("/"), token=token)

    connect_s = wait_for_robot(stack, args.robot, args.connect_timeout)
    print(f"compose_episode: robot {args.robot} connected after {connect_s:.1f} s", flush=True)
    task = run_task(stack, args.robot, args.scenario, args.seed, args.mode, args.task_timeout)
    scraped = wait_for_counters(stack, task["brain_calls"], args.scrape_timeout)
    counters_match = scraped == {k: v for k, v in task["brain_calls"].items() if v}
    backends = serving_backends(stack)
    figures = {
        "task_id": task["id"], "scenario": args.scenario, "seed": args.seed, "mode": args.mode,
        "state": task["state"], "reason": task["reason"], "twin_success": task["twin_success"],
        "episode_wall_s": task["wall_s"], "brain_calls": task["brain_calls"], "preemptions": task["preemptions"],
        "prometheus_brain_calls": scraped, "counters_match": counters_match, "run_dir": task["run_dir"],
        "backends": backends,
    }
    print("compose_episode: " + json.dumps(figures, sort_keys=True), flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    problems = []
    if task["state"] != "succeeded":
        problems.append(f"episode ended {task['state']!r} ({task['reason']})")
    if task["twin_success"] is False:
        problems.append("the twin's privileged truth says the task was not achieved")
    if not counters_match:
        problems.append(f"Prometheus Brain calls by reason {scraped} != the task's {task['brain_calls']}")
    if args.critic_backend is not None and backends.get("critic") != args.critic_backend:
        problems.append(f"the Critic runs {backends.get('critic')!r}, not {args.critic_backend!r}")
    for p in problems:
        print(f"compose_episode: FAIL: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
