"""The orchestrator's HTTP app (/metrics, /api/health, the panel's router) and the process: start, serve, SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from orchestrator import cli
from orchestrator.http import create_app
from orchestrator.service import Orchestrator

DESIGN_METRICS = ("trisystem_brain_calls_total", "trisystem_critic_evaluations_total", "trisystem_preemptions_total",
                  "trisystem_chunks_discarded_total", "trisystem_control_overruns_total", "trisystem_critic_value",
                  "trisystem_actions_buffered", "trisystem_epoch", "trisystem_rpc_seconds",
                  "trisystem_control_period_seconds")


def test_metrics_and_health(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRISYSTEM_TOKEN", "t" * 32)
    client = TestClient(create_app(Orchestrator()))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    for name in DESIGN_METRICS:
        assert f"# TYPE {name} " in r.text, name
    health = client.get("/api/health").json()
    assert health["status"] == "ok" and health["robots"] == []
    assert "/api/tasks" in client.get("/openapi.json").json()["paths"]  # the panel's router is included


def test_config_from_args(tmp_path: Path) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    cli.register(parser, "orchestrator")
    thresholds = tmp_path / "t.json"
    thresholds.write_text(json.dumps({"tau_succ": {"pick and place the cup": -0.08}, "n_stag": {"x": 90}}))
    args = parser.parse_args(["--brain", "gpu-box:8711", "--n-stag", "60", "--tau-succ", "-0.05", "--time-limit",
                              "99", "--thresholds", str(thresholds)])
    config = cli.config_from_args(args)
    assert config.endpoints.brain == "gpu-box:8711"
    assert config.scheduler.n_stag == 60 and config.scheduler.tau_succ == -0.05
    assert config.scheduler.tau_for("pick and place the cup") == -0.08
    assert config.scheduler.n_stag_for("x") == 90
    assert config.session.time_limit_s == 99
    with pytest.raises(ValueError, match="tau_succ"):
        cli.config_from_args(parser.parse_args(["--tau-succ", "0.3"]))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_process_serves_and_stops_on_sigterm(tmp_path: Path) -> None:
    http_port, link_port = _free_port(), _free_port()
    env = {**os.environ, "TRISYSTEM_HOME": str(tmp_path), "TRISYSTEM_TOKEN": "t" * 32}
    proc = subprocess.Popen([sys.executable, "-m", "trisystem.cli", "orchestrator", "--http-port", str(http_port),
                             "--link-port", str(link_port), "--log-level", "warning"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/api/health", timeout=1) as r:
                    health = json.loads(r.read())
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"orchestrator did not come up: {proc.stdout.read()!r}") from None  # type: ignore[union-attr]
                time.sleep(0.2)
        assert health["link_port"] == link_port
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=2) as r:
            assert b"trisystem_brain_calls_total" in r.read()
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert time.monotonic() - started < 5
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
