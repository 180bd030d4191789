"""The panel's routes on the orchestrator's real HTTP app, without robots or model servers (fast): the page and its
files, the OpenAPI document, the bearer token, request validation, unknown ids and CORS. What needs a running
episode is in ``test_panel_api.py``."""

from __future__ import annotations

import argparse

import pytest
from fastapi.testclient import TestClient

from orchestrator import cli
from orchestrator.http import create_app
from orchestrator.service import Orchestrator
from robot_agent.twin.task import SCENARIOS
from trisystem import vocabulary

TOKEN = "fast-tests-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client() -> TestClient:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TRISYSTEM_TOKEN", TOKEN)
        app = create_app(Orchestrator())
    return TestClient(app)


def errors(reply) -> dict[str, str]:
    """A 422's validation errors, field path -> message."""
    return {".".join(str(p) for p in e["loc"][1:]): e["msg"] for e in reply.json()["detail"]}


def test_page_and_only_its_files_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for name in ("app.js", "chart.js", "style.css"):
        assert f"/static/{name}" in page.text
        assert client.get(f"/static/{name}").status_code == 200
    for name in ("index.html", "..%2Fapi%2Froutes.py", "%2Fetc%2Fpasswd", "nope.js"):
        assert client.get(f"/static/{name}").status_code == 404, name


def test_options_come_from_the_scheduler_the_twin_and_the_vocabulary(client):
    options = client.get("/api/options").json()
    assert options["modes"] == ["tri", "dual", "single"]
    assert options["scenarios"] == list(SCENARIOS)
    assert options["instruction"] == vocabulary.load().instruction
    assert -0.1 < options["tau_succ"] < 0


def test_openapi_marks_only_mutating_endpoints_as_secured_and_lists_the_enums(client):
    spec = client.get("/openapi.json").json()
    secured = {(path, method) for path, ops in spec["paths"].items() for method, op in ops.items()
               if op.get("security")}
    assert secured == {("/api/tasks", "post"), ("/api/tasks/{task_id}/stop", "post")}
    body = spec["components"]["schemas"]["TaskCreate"]["properties"]
    assert body["scenario"]["enum"] == list(SCENARIOS)
    assert spec["components"]["schemas"]["Mode"]["enum"] == ["tri", "dual", "single"]
    links = spec["paths"]["/api/tasks"]["post"]["responses"]["201"]["links"]
    assert {link["operationId"] for link in links.values()} == {"get_task", "stop_task", "task_events"}


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong-token-0123456789"},
                                     {"Authorization": f"Basic {TOKEN}"}, {"Authorization": f"Bearer {TOKEN}x"}])
@pytest.mark.parametrize("path", ["/api/tasks", "/api/tasks/some-task/stop"])
def test_mutating_endpoints_refuse_a_missing_or_wrong_token(client, headers, path):
    reply = client.post(path, json={"robot": "twin-0"}, headers=headers)
    assert reply.status_code == 401, reply.text
    assert reply.headers["www-authenticate"].startswith("Bearer")


@pytest.mark.parametrize(("body", "field"), [
    ({"mode": "quad"}, "mode"),
    ({"scenario": "kitchen"}, "scenario"),
    ({"seed": -1}, "seed"),
    ({"seed": "zero"}, "seed"),
    ({"seed": 2**31}, "seed"),
    ({"instruction": "   "}, "instruction"),
    ({"instruction": "x" * 501}, "instruction"),
    ({"time_limit_s": 0}, "time_limit_s"),
    ({"robot": "no spaces allowed"}, "robot"),
    ({"robot": ""}, "robot"),
    ({"speed": "fast"}, "speed"),
])
def test_malformed_requests_get_422_naming_the_field(client, body, field):
    reply = client.post("/api/tasks", json={"robot": "twin-0", **body}, headers=AUTH)
    assert reply.status_code == 422, reply.text
    assert field in errors(reply), reply.text


def test_unknown_scenario_message_lists_the_valid_ones(client):
    reply = client.post("/api/tasks", json={"robot": "twin-0", "scenario": "kitchen"}, headers=AUTH)
    assert all(name in errors(reply)["scenario"] for name in SCENARIOS)


def test_missing_robot_and_non_json_bodies_get_422(client):
    reply = client.post("/api/tasks", json={"scenario": "ordered"}, headers=AUTH)
    assert reply.status_code == 422 and "robot" in errors(reply)
    reply = client.post("/api/tasks", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"})
    assert reply.status_code == 422


def test_unknown_ids_get_404(client):
    assert client.get("/api/tasks").json() == []
    assert client.get("/api/robots").json() == []
    for reply in (client.get("/api/tasks/no-such-task"), client.get("/api/tasks/no-such-task/events"),
                  client.post("/api/tasks/no-such-task/stop", headers=AUTH),
                  client.get("/api/robots/no-such-robot/frame.jpg")):
        assert reply.status_code == 404, reply.text
        assert "no-such" in reply.json()["detail"]


def test_no_permissive_cors(client):
    origin = {"Origin": "http://elsewhere.invalid"}
    preflight = client.options("/api/tasks", headers={**origin, "Access-Control-Request-Method": "POST",
                                                       "Access-Control-Request-Headers": "authorization"})
    assert "access-control-allow-origin" not in preflight.headers
    assert "access-control-allow-origin" not in client.get("/api/tasks", headers=origin).headers


def test_the_orchestrator_binds_loopback_unless_configured():
    parser = argparse.ArgumentParser()
    cli.register(parser, "orchestrator")
    assert parser.parse_args([]).host == "127.0.0.1"
    assert parser.parse_args(["--host", "0.0.0.0"]).host == "0.0.0.0"
