"""The Prometheus config, the Grafana provisioning and the dashboard, checked without a running stack.

The checks against real /metrics output and a real Prometheus are in ``test_prometheus_episode.py``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest
import yaml
from prometheus_client import generate_latest

from orchestrator import metrics as orchestrator_metrics
from services.common.metrics import ServerMetrics

ROOT = Path(__file__).resolve().parents[2]
PROMETHEUS_YML = ROOT / "docker" / "prometheus" / "prometheus.yml"
GRAFANA = ROOT / "docker" / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "trisystem.json"
# docs/architecture.md, "Processes and ports": the orchestrator's HTTP port and each model server's gRPC port + 1000.
SCRAPE_PORTS = {"orchestrator": 8700, "brain": 9711, "cerebellum": 9712, "critic": 9713}
# The panels the observability issue asks for, by a word of their title.
REQUIRED_PANELS = ("Brain (VLM) call rate by reason", "Critic evaluation rate", "Preemptions by reason",
                   "latency quantiles", "Control-period jitter")


def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        pytest.skip("promtool missing: install Debian's prometheus package (scripts/setup.sh does)")
    return path


def dashboard_panels() -> list[dict]:
    panels = json.loads(DASHBOARD.read_text())["panels"]
    return [p for p in panels if p["type"] != "row"]


def test_prometheus_config_is_valid():
    out = subprocess.run([promtool(), "check", "config", str(PROMETHEUS_YML)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_prometheus_scrapes_the_orchestrator_and_the_three_servers_on_loopback():
    config = yaml.safe_load(PROMETHEUS_YML.read_text())
    jobs = {job["job_name"]: [t for sc in job["static_configs"] for t in sc["targets"]]
            for job in config["scrape_configs"]}
    assert jobs == {name: [f"127.0.0.1:{port}"] for name, port in SCRAPE_PORTS.items()}
    for job in config["scrape_configs"]:
        # A target label "service" would clash with the metrics' own service label.
        assert all("labels" not in sc for sc in job["static_configs"]), job["job_name"]


def test_grafana_provisioning_points_at_the_dashboard_and_its_datasource():
    datasources = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "prometheus.yml").read_text())
    (source,) = datasources["datasources"]
    assert source["type"] == "prometheus" and source["url"].startswith("http://127.0.0.1:")
    providers = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "trisystem.yml").read_text())
    (provider,) = providers["providers"]
    assert provider["type"] == "file" and provider["options"]["path"]
    for variable in json.loads(DASHBOARD.read_text())["templating"]["list"]:
        assert variable["datasource"]["uid"] == source["uid"], variable["name"]
    for panel in dashboard_panels():
        assert panel["datasource"]["uid"] == source["uid"], panel["title"]
        for target in panel["targets"]:
            assert target["datasource"]["uid"] == source["uid"], panel["title"]


def test_dashboard_has_the_required_panels_each_with_a_trisystem_query():
    panels = dashboard_panels()
    titles = [p["title"] for p in panels]
    for required in REQUIRED_PANELS:
        assert any(required.lower() in t.lower() for t in titles), f"no panel titled like {required!r}: {titles}"
    ids = [p["id"] for p in json.loads(DASHBOARD.read_text())["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for panel in panels:
        assert panel["targets"], panel["title"]
        for target in panel["targets"]:
            assert re.search(r"\btrisystem_\w+", target["expr"]), (panel["title"], target["expr"])


def test_promtool_accepts_the_in_process_registries():
    # The stack test checks the real endpoints after an episode; this one keeps a check in the fast suite.
    server = ServerMetrics("brain")
    server.model_seconds.observe(0.01)
    server.count("Plan", "OK")
    for text in (orchestrator_metrics.exposition(), generate_latest(server.registry)):
        out = subprocess.run([promtool(), "check", "metrics"], input=text, capture_output=True)
        assert out.returncode == 0 and not out.stdout.strip(), (out.stdout + out.stderr).decode()


def test_observe_script_serves_prometheus_on_loopback(tmp_path):
    if shutil.which("prometheus") is None:
        pytest.skip("prometheus missing: install Debian's prometheus package (scripts/setup.sh does)")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PROMETHEUS_LISTEN": f"127.0.0.1:{port}", "TRISYSTEM_HOME": str(tmp_path)}
    process = subprocess.Popen(["bash", str(ROOT / "scripts" / "observe.sh")], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 20
        while True:
            assert process.poll() is None, process.stdout.read().decode()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/-/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "Prometheus did not become ready"
            time.sleep(0.3)
        while True:  # target discovery follows readiness by a moment
            targets = httpx.get(f"http://127.0.0.1:{port}/api/v1/targets").json()["data"]["activeTargets"]
            jobs = {t["labels"]["job"] for t in targets}
            if jobs or time.monotonic() > deadline:
                break
            time.sleep(0.3)
        assert jobs == set(SCRAPE_PORTS)
        assert (tmp_path / ".trisystem" / "prometheus").is_dir()
    finally:
        process.terminate()
        process.wait(10)
