"""End to end on loopback: oracle Brain, scripted Cerebellum and oracle Critic servers, the orchestrator, and the
agent on the twin. Episodes run in real time (20 Hz), so the full Fallen and the failure cases are slow-marked;
the full Ordered episode and the Cerebellum kill stay in the default run."""

from __future__ import annotations

import time

import pytest

from trisystem import vocabulary
from trisystem.launcher import grpc_serving, orchestrator_up

VOCAB = vocabulary.load()
GOALS = 3  # large bowl, small bowl, cup: the goal subtasks of "arrange the tableware"


def assert_no_stale_actions(ep) -> None:
    """After a flush to epoch e, the agent never executes an action of an older epoch: the executed epochs never
    go down, and every executed epoch is one the orchestrator sent a chunk for."""
    epochs = ep.executed_epochs
    assert epochs, "the agent executed nothing"
    assert all(a <= b for a, b in zip(epochs, epochs[1:], strict=False)), "an older epoch ran after a newer one"
    sent = {r["epoch"] for r in ep.of_type("chunk") if r.get("executed")}
    assert set(epochs) <= sent
    for flush in ep.of_type("flush"):
        later = [e for e in epochs if e >= flush["epoch"]]
        if later:
            first = epochs.index(later[0])
            assert min(epochs[first:]) >= flush["epoch"]
    refused = [c for c in ep.chunks if not c.accepted]
    assert all("stale epoch" in c.reason or "older than" in c.reason or "nothing left" in c.reason for c in refused)


def assert_tri_brain_calls(ep) -> None:
    """Tri: the Brain is called once at the start and once per preemption (completed subtask, anomaly,
    stagnation), never per chunk: calls = completed subtasks + anomalies (+ stagnations) + 1."""
    calls, pre = ep.summary["brain_calls"], ep.summary["preemptions"]
    assert calls.get("start") == 1 and "chunk" not in calls
    for reason in ("completed", "anomaly", "stagnation"):
        assert calls.get(reason, 0) == pre.get(reason, 0), reason
    assert sum(calls.values()) == calls.get("completed", 0) + pre.get("anomaly", 0) + pre.get("stagnation", 0) + 1
    brain = ep.of_type("brain")
    assert len(brain) == sum(calls.values()) and brain[-1]["subtask"] == VOCAB.terminal


def test_ordered_tri_episode_succeeds(runtime) -> None:
    ep = runtime.run("ordered", "tri", seed=0, time_limit_s=150)
    assert ep.status["state"] == "succeeded", ep.status["reason"]
    assert ep.status["twin_success"] is True
    assert_tri_brain_calls(ep)
    assert ep.summary["brain_calls"] == {"start": 1, "completed": GOALS}  # no push in Ordered: nothing else
    assert ep.summary["subtasks"][-1] == VOCAB.terminal
    assert_no_stale_actions(ep)
    assert ep.summary["chunks_sent"] >= 3
    assert (ep.run_dir / "timeline.png").stat().st_size > 10_000
    assert (ep.run_dir / "head.mp4").stat().st_size > 10_000


@pytest.mark.slow
def test_fallen_tri_episode_recovers_and_succeeds(runtime) -> None:
    ep = runtime.run("fallen", "tri", seed=0, time_limit_s=180)
    assert ep.status["state"] == "succeeded", ep.status["reason"]
    assert ep.status["twin_success"] is True
    recovery = {s.text for s in VOCAB.subtasks if s.recovery}
    assert_tri_brain_calls(ep)
    aci = [r for r in ep.of_type("trigger") if r["trigger"] == "anomaly"]
    assert aci and all(r["memory"] == VOCAB.memory_accident for r in aci)
    # every <aci> preemption makes the Brain answer the recovery subtask; the goals and a recovery complete
    assert all(r["subtask"] in recovery for r in ep.of_type("brain") if r["reason"] == "anomaly")
    assert ep.summary["brain_calls"]["completed"] >= GOALS + 1
    assert_no_stale_actions(ep)


@pytest.mark.slow
def test_dual_calls_the_brain_once_per_chunk(runtime) -> None:
    ep = runtime.run("ordered", "dual", seed=0, time_limit_s=25)
    chunks = ep.of_type("chunk")
    assert chunks
    assert set(ep.summary["brain_calls"]) == {"chunk"}
    assert ep.summary["brain_calls"]["chunk"] == len(chunks)
    assert ep.summary["preemptions"] == {}
    assert not ep.of_type("verdict")  # dual runs no Critic
    assert_no_stale_actions(ep)


def _kill_mid_episode(runtime, service: str, settle_s: float) -> None:
    agent = runtime.agent
    executed_before = len(agent.log.executed())
    task_id = runtime.start("ordered", "tri", seed=0, time_limit_s=120)
    try:
        deadline = time.monotonic() + 60
        while len(agent.log.executed()) < executed_before + 20:
            assert time.monotonic() < deadline, "the episode did not start executing"
            time.sleep(0.1)
        runtime.stack.kill(service)
        deadline = time.monotonic() + settle_s
        while runtime.task(task_id)["state"] != "degraded":
            assert time.monotonic() < deadline, f"task not degraded {settle_s} s after killing the {service}"
            time.sleep(0.2)
        time.sleep(1.0)  # the hold's flush reaches the agent
        n = len(agent.log.records())
        time.sleep(2.0)
        recent = agent.log.records()[n:]
        assert len(recent) >= 20, "the execute loop stopped ticking"
        assert all(r.held for r in recent), "the robot kept executing with a dead model server"
        assert len({r.command for r in recent}) == 1, "holding means one constant command"
        task = runtime.task(task_id)
        assert task["state"] == "degraded" and service in task["reason"]
        assert orchestrator_up(runtime.config) and agent.link.connected
        others = [c for c in runtime.stack.children if c.name != service]
        assert all(c.process.poll() is None for c in others), "another process died"
        final = runtime.stop(task_id)
        assert final["done"]
    finally:
        if runtime.stack.child(service).process.poll() is not None:
            runtime.stack.restart(service)
    assert grpc_serving(f"{runtime.config.host}:{getattr(runtime.config, service + '_port')}")


def test_killing_the_cerebellum_holds_and_degrades(runtime) -> None:
    _kill_mid_episode(runtime, "cerebellum", settle_s=20)


@pytest.mark.slow
@pytest.mark.parametrize("service, settle_s", [("critic", 20), ("brain", 60)])
def test_killing_a_server_holds_and_degrades(runtime, service: str, settle_s: float) -> None:
    _kill_mid_episode(runtime, service, settle_s)
