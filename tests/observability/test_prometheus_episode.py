"""Observability on the real stack: one twin episode, then every /metrics endpoint passes ``promtool check metrics``
and carries the documented names and labels (``docs/architecture.md``, "Metrics"), a real Prometheus (Debian's)
running the config in ``docker/prometheus`` reports the Brain calls by reason that the episode made, and every
Grafana panel's PromQL names only metrics the services export and evaluates without error."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from trisystem.launcher import free_ports

ROOT = Path(__file__).resolve().parents[2]
PROMETHEUS_YML = ROOT / "docker" / "prometheus" / "prometheus.yml"
DASHBOARD = ROOT / "docker" / "grafana" / "dashboards" / "trisystem.json"
EPISODE_LIMIT_S = 120.0
BRAIN_REASONS = {"start", "completed", "anomaly", "stagnation", "chunk"}
# Panels that must show data after one Tri-System episode.
REQUIRED_PANELS = ("Brain (VLM) call rate by reason", "Critic evaluation rate", "Preemptions by reason",
                   "RPC latency quantiles by service (client side)", "Model time quantiles by service (server side)",
                   "Control-period jitter")
# docs/architecture.md, "Metrics": every metric and its labels (histograms: without "le").
DOCUMENTED = {
    "orchestrator": {
        "trisystem_brain_calls": ("counter", {"robot", "reason"}),
        "trisystem_critic_evaluations": ("counter", {"robot"}),
        "trisystem_preemptions": ("counter", {"robot", "reason"}),
        "trisystem_triggers_withheld": ("counter", {"robot", "reason"}),  # the scheduler's extensions
        "trisystem_brain_no_plan": ("counter", {"robot"}),
        "trisystem_chunks_discarded": ("counter", {"robot", "reason"}),
        "trisystem_control_overruns": ("counter", {"robot"}),
        "trisystem_critic_value": ("gauge", {"robot"}),
        "trisystem_actions_buffered": ("gauge", {"robot"}),
        "trisystem_epoch": ("gauge", {"robot"}),
        "trisystem_rpc_seconds": ("histogram", {"robot", "service", "method"}),
        "trisystem_control_period_seconds": ("histogram", {"robot"}),
    },
    "server": {"trisystem_model_seconds": ("histogram", {"service"}),
               # which backend serves
               "trisystem_server_info": ("gauge", {"service", "backend", "checkpoint_sha256", "reads_privileged"})},
}
SUFFIXES = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum"), "gauge": ("",)}


def metrics_urls(panel) -> dict[str, str]:
    c = panel.stack.config
    return {"orchestrator": f"{c.http_url}/metrics", "brain": f"http://{c.host}:{c.brain_port + 1000}/metrics",
            "cerebellum": f"http://{c.host}:{c.cerebellum_port + 1000}/metrics",
            "critic": f"http://{c.host}:{c.critic_port + 1000}/metrics"}


def exported_names(text: str) -> set[str]:
    """Every series name an exposition declares: sample names, and for families without samples yet, the names
    their type implies (a labelled counter has no ``_total`` sample before its first increment)."""
    names: set[str] = set()
    for family in text_string_to_metric_families(text):
        names.update(s.name for s in family.samples)
        names.update(family.name + suffix for suffix in SUFFIXES.get(family.type, ("",)))
    return names


def promql_metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression reads (label matchers and strings removed first)."""
    expr = re.sub(r'"(?:[^"\\]|\\.)*"', "", expr)
    expr = re.sub(r"\{[^}]*\}", "", expr)
    return set(re.findall(r"\btrisystem_[a-z0-9_]+\b", expr))


@pytest.fixture(scope="module")
def prometheus(panel, tmp_path_factory) -> Iterator[str]:
    """Debian's Prometheus with docker/prometheus/prometheus.yml, its targets moved to the test stack's ports and
    its scrape interval shortened; the base URL of its HTTP API."""
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("prometheus missing: install Debian's prometheus package (scripts/setup.sh does)")
    home = tmp_path_factory.mktemp("prometheus")
    config = yaml.safe_load(PROMETHEUS_YML.read_text())
    config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    urls = metrics_urls(panel)
    for job in config["scrape_configs"]:
        target = httpx.URL(urls[job["job_name"]])
        job["static_configs"] = [{"targets": [f"{target.host}:{target.port}"]}]
    (home / "prometheus.yml").write_text(yaml.safe_dump(config))
    listen = f"127.0.0.1:{free_ports(1)[0]}"
    log = (home / "prometheus.log").open("wb")
    process = subprocess.Popen([binary, f"--config.file={home / 'prometheus.yml'}", f"--web.listen-address={listen}",
                                f"--storage.tsdb.path={home / 'data'}"], stdout=log, stderr=subprocess.STDOUT)
    base = f"http://{listen}"
    try:
        deadline = time.monotonic() + 30
        while True:
            assert process.poll() is None, (home / "prometheus.log").read_text()[-2000:]
            targets = []
            try:
                reply = httpx.get(f"{base}/api/v1/targets", timeout=1.0)
                # Until it is ready, Prometheus answers 503 with a plain-text body.
                if reply.status_code == 200:
                    targets = reply.json()["data"]["activeTargets"]
            except httpx.HTTPError:
                pass
            if len(targets) == 4 and all(t["health"] == "up" for t in targets):
                break
            assert time.monotonic() < deadline, f"targets not all up: {targets}"
            time.sleep(0.5)
        yield base
    finally:
        process.terminate()
        process.wait(10)
        log.close()


@pytest.fixture(scope="module")
def episode(panel, prometheus) -> dict:
    """One Tri-System episode on the Ordered twin scenario, to its end (success or its time limit), while Prometheus
    scrapes; its final status."""
    with httpx.Client(base_url=panel.url, timeout=10.0) as client:
        reply = client.post("/api/tasks", json={"robot": panel.robot, "mode": "tri", "scenario": "ordered",
                                                "seed": 0, "time_limit_s": EPISODE_LIMIT_S}, headers=panel.auth)
        assert reply.status_code == 201, reply.text
        task_id = reply.json()["id"]
        deadline = time.monotonic() + EPISODE_LIMIT_S + 30
        while not (task := client.get(f"/api/tasks/{task_id}").json())["done"]:
            if time.monotonic() > deadline:
                client.post(f"/api/tasks/{task_id}/stop", headers=panel.auth)
                pytest.fail(f"episode not over {EPISODE_LIMIT_S + 30:.0f} s after its start: {task}")
            time.sleep(0.5)
    # What is checked here is that Prometheus sees what the episode did, whichever way it ended; the runtime's own
    # integration tests require success.
    assert task["state"] in ("succeeded", "timeout"), task
    return task


@pytest.fixture(scope="module")
def scrapes(panel, episode) -> dict[str, str]:
    """The text of every /metrics endpoint after the episode."""
    return {job: httpx.get(url, timeout=5.0).text for job, url in metrics_urls(panel).items()}


def query(base: str, promql: str) -> list[dict]:
    reply = httpx.get(f"{base}/api/v1/query", params={"query": promql}, timeout=5.0).json()
    assert reply["status"] == "success", (promql, reply)
    return reply["data"]["result"]


def test_every_metrics_endpoint_passes_promtool(scrapes):
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool missing: install Debian's prometheus package (scripts/setup.sh does)")
    for job, text in scrapes.items():
        out = subprocess.run([promtool, "check", "metrics"], input=text.encode(), capture_output=True)
        assert out.returncode == 0 and not out.stdout.strip(), f"{job}: {(out.stdout + out.stderr).decode()}"


def test_documented_names_types_and_labels(scrapes, episode):
    for job, text in scrapes.items():
        families = {f.name: f for f in text_string_to_metric_families(text)}
        for name, (kind, labels) in DOCUMENTED["orchestrator" if job == "orchestrator" else "server"].items():
            assert name in families, f"{job} does not export {name}"
            assert families[name].type == kind, (job, name, families[name].type)
            for sample in families[name].samples:
                if sample.name.endswith("_created"):
                    continue
                assert set(sample.labels) - {"le"} == labels, (job, sample)
        if job != "orchestrator":
            assert {s.labels["service"] for s in families["trisystem_model_seconds"].samples} == {job}
    orchestrator = {f.name: f for f in text_string_to_metric_families(scrapes["orchestrator"])}
    reasons = {s.labels["reason"] for s in orchestrator["trisystem_brain_calls"].samples}
    assert reasons <= BRAIN_REASONS and "start" in reasons
    rpcs = {(s.labels["service"], s.labels["method"]) for s in orchestrator["trisystem_rpc_seconds"].samples}
    assert {("brain", "Plan"), ("cerebellum", "Act"), ("critic", "Evaluate")} <= rpcs


def test_prometheus_reports_the_episodes_brain_calls_by_reason(prometheus, episode):
    expected = {reason: n for reason, n in episode["brain_calls"].items() if n}
    summary = json.loads((Path(episode["run_dir"]) / "summary.json").read_text())
    assert expected["start"] == 1 and sum(expected.values()) >= 2, expected
    if episode["state"] == "succeeded":
        assert "completed" in expected, expected
    # Prometheus scrapes every second: wait until it has seen the final counters.
    deadline = time.monotonic() + 15
    while True:
        got = {r["metric"]["reason"]: int(float(r["value"][1]))
               for r in query(prometheus, 'sum by (reason) (trisystem_brain_calls_total{job="orchestrator"})')}
        got = {k: v for k, v in got.items() if v}
        if got == expected or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert got == expected, f"Prometheus {got} != the task's Brain calls {expected} (summary: {summary})"
    print(f"episode {episode['state']}: Prometheus Brain calls by reason {got}")
    rate = query(prometheus, "sum by (reason) (rate(trisystem_brain_calls_total[1m]))")
    assert {r["metric"]["reason"] for r in rate} <= set(expected)
    assert any(float(r["value"][1]) > 0 for r in rate), rate
    evaluations = query(prometheus, "sum(trisystem_critic_evaluations_total)")
    assert evaluations and float(evaluations[0]["value"][1]) > 0


def test_every_dashboard_query_names_exported_metrics_and_evaluates(prometheus, scrapes):
    exported = set().union(*(exported_names(text) for text in scrapes.values()))
    panels = [p for p in json.loads(DASHBOARD.read_text())["panels"] if p["type"] != "row"]
    for panel in panels:
        for target in panel["targets"]:
            names = promql_metric_names(target["expr"])
            assert names, (panel["title"], target["expr"])
            missing = names - exported
            assert not missing, f"panel {panel['title']!r} reads {sorted(missing)}, which no service exports"
            # Grafana's variables: the rate window, and the robot selector at "All".
            promql = target["expr"].replace("$__rate_interval", "1m").replace("$robot", ".*")
            result = query(prometheus, promql)
            if panel["title"] in REQUIRED_PANELS:
                assert result, f"panel {panel['title']!r}: {promql} has no data after the episode"
