"""``trisystem up`` starts the five processes, waits for health, and stops them all on SIGTERM."""

from __future__ import annotations

import contextlib
import os
import queue
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from trisystem.launcher import StackConfig, free_ports, grpc_serving, orchestrator_up, robot_connected


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_serves_until_sigterm(tmp_path: Path) -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    env = dict(os.environ, TRISYSTEM_HOME=str(tmp_path), TRISYSTEM_TOKEN=secrets.token_urlsafe(24))
    argv = [sys.executable, "-m", "trisystem.cli", "up", "--critic-backend", "oracle", "--robot-id", "up-0",
            "--brain-port", str(brain), "--cerebellum-port", str(cerebellum), "--critic-port", str(critic),
            "--http-port", str(http), "--link-port", str(link)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = _lines(proc)
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 150
        while not any("control panel" in s for s in seen):
            assert proc.poll() is None, "".join(seen)
            assert time.monotonic() < deadline, "trisystem up never got ready:\n" + "".join(seen)
            with contextlib.suppress(queue.Empty):
                seen.append(lines.get(timeout=1))
        pids = [int(m.group(1)) for s in seen if (m := re.search(r"pid (\d+)", s))]
        assert len(pids) == 5
        config = StackConfig(http_port=http, link_port=link, robot_id="up-0")
        assert orchestrator_up(config) and robot_connected(config)
        assert all(grpc_serving(f"127.0.0.1:{p}") for p in (brain, cerebellum, critic))
        assert (tmp_path / "runs" / "stack" / "orchestrator.log").exists()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert time.monotonic() - t0 < 8.0
        assert not [p for p in pids if _alive(p)]
        assert not orchestrator_up(config)
    finally:
        if proc.poll() is None:
            proc.kill()
