"""The agent against a real grpc.aio AgentLink server: upload, execute, flush, refuse, hold, reconnect."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.agent import Agent, AgentConfig
from robot_agent.link import AgentLinkClient, LinkConfig
from trisystem import codec
from trisystem.v1 import agent_pb2
from trisystem.v1 import common_pb2 as pb

Report = agent_pb2.AgentReport


def _wait_for(predicate, timeout: float = 5.0, what: str = "condition") -> None:
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def agent(robot, link_server):
    config = AgentConfig(robot_id="test-0", robot_kind="kinematic", stats_every_s=0.2,
                         link=LinkConfig(target=link_server.target, backoff_initial_s=0.05, backoff_max_s=0.2,
                                         connect_timeout_s=0.5))
    a = Agent(robot, config)
    a.start()
    _wait_for(lambda: link_server.streams >= 1 and link_server.of_kind("hello"), what="hello")
    yield a
    a.stop()


def ramp(h: int, start: float = 0.0, step: float = 0.01) -> np.ndarray:
    """A chunk moving every joint slowly (well within the speed limit)."""
    return (start + step * np.arange(1, h + 1, dtype=np.float32))[:, None].repeat(14, axis=1)


def chunk_msg(actions: np.ndarray, epoch: int, seq: int = 0) -> agent_pb2.AgentDown:
    return agent_pb2.AgentDown(chunk=codec.chunk_to_proto(actions, epoch=epoch, observation_seq=seq, dt=0.05,
                                                          model_seconds=0.0, subtask="test"))


def test_hello_then_observations_and_stats(agent, link_server) -> None:
    hello = link_server.of_kind("hello")[0]
    assert link_server.ups[0].WhichOneof("msg") == "hello"
    assert (hello.robot_id, hello.robot_kind, hello.state_dim, hello.action_dim) == ("test-0", "kinematic", 14, 14)
    assert list(hello.cameras) == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    assert hello.control_hz == pytest.approx(20.0)
    _wait_for(lambda: len(link_server.of_kind("observation")) >= 3, what="observations")
    obs = link_server.of_kind("observation")
    seqs = [o.seq for o in obs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert obs[-1].capture_time > obs[0].capture_time
    decoded = codec.observation_from_proto(obs[-1], cameras=("cam_high", "cam_left_wrist", "cam_right_wrist"))
    assert decoded.state.shape == (14,)
    assert not obs[-1].HasField("privileged")
    _wait_for(lambda: link_server.reports(Report.CONTROL_STATS), what="control stats")
    stats = link_server.reports(Report.CONTROL_STATS)[0].control
    assert stats.ticks_total > 0 and len(stats.periods) > 0
    assert all(0.02 < p < 0.2 for p in stats.periods)


def test_holds_when_buffer_empty(agent, robot) -> None:
    _wait_for(lambda: len(robot.applied) >= 5, what="ticks")
    applied = robot.applied_since(0)
    assert all(np.array_equal(a, applied[0]) for a in applied)
    assert all(r.held for r in agent.log.records())


def test_executes_chunk_then_holds_last_command(agent, robot, link_server) -> None:
    c = ramp(10)
    link_server.push(chunk_msg(c, epoch=1))
    _wait_for(lambda: len(agent.log.executed()) == 10, what="10 executed actions")
    _wait_for(lambda: link_server.reports(Report.BUFFER_EMPTY), what="BUFFER_EMPTY")
    executed = agent.log.executed()
    assert [r.epoch for r in executed] == [1] * 10
    assert [r.index for r in executed] == list(range(10))
    np.testing.assert_allclose([r.command for r in executed], c, atol=1e-6)
    n = len(robot.applied)
    _wait_for(lambda: len(robot.applied) >= n + 3, what="hold ticks")
    for a in robot.applied_since(n):
        np.testing.assert_allclose(a, c[-1], atol=1e-6)
    assert link_server.latest_observation().epoch_executing == 1


def test_flush_drops_older_epoch_and_refuses_late_chunks(agent, link_server) -> None:
    link_server.push(chunk_msg(ramp(200, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 3, what="epoch 1 running")
    link_server.push(agent_pb2.AgentDown(flush=agent_pb2.Flush(epoch=2)))
    _wait_for(lambda: agent.buffer.floor_epoch == 2, what="flush")
    link_server.push(chunk_msg(ramp(20, step=0.001), epoch=1))  # a late reply for the old plan
    _wait_for(lambda: agent.chunks_refused == 1, what="late chunk refused")
    link_server.push(chunk_msg(ramp(5, start=0.01, step=0.001), epoch=2))
    _wait_for(lambda: any(r.epoch == 2 for r in agent.log.executed()), what="epoch 2 executed")
    _wait_for(lambda: len(agent.buffer) == 0, what="epoch 2 done")
    epochs = [r.epoch for r in agent.log.executed()]
    first_new = epochs.index(2)
    assert all(e == 1 for e in epochs[:first_new])
    assert all(e == 2 for e in epochs[first_new:])
    assert first_new < 200


def test_a_flush_begins_a_hold_at_the_next_tick(agent, robot, link_server) -> None:
    link_server.push(chunk_msg(ramp(200, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 3, what="epoch 1 running")
    link_server.push(agent_pb2.AgentDown(flush=agent_pb2.Flush(epoch=2)))
    _wait_for(lambda: agent.holds, what="a hold")
    (hold,) = agent.holds
    flush = next(r for r in agent.links if r.kind == "flush")
    assert hold.cause == "flushed" and flush.epoch == 2 and hold.dry_time <= flush.time
    assert hold.hold_tick == hold.last_tick + 1 and 0 <= hold.delay < 0.5
    assert agent.metrics.holds["flushed"]._value.get() == 1
    assert agent.metrics.hold_delay._sum.get() == pytest.approx(hold.delay)


@pytest.mark.parametrize("actions, match", [
    (np.full((50, 14), np.nan, dtype=np.float32), "NaN or inf"),
    (np.zeros((50, 13), dtype=np.float32), "shape"),
])
def test_bad_chunk_is_refused_with_hold_and_report(agent, robot, link_server, actions, match) -> None:
    link_server.push(chunk_msg(ramp(100, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 2, what="running")
    link_server.push(chunk_msg(actions, epoch=1))
    _wait_for(lambda: link_server.reports(Report.ACTION_REJECTED), what="ACTION_REJECTED")
    report = link_server.reports(Report.ACTION_REJECTED)[0]
    assert match in report.detail and report.epoch == 1
    n_exec = len(agent.log.executed())
    n = len(robot.applied)
    _wait_for(lambda: len(robot.applied) >= n + 4, what="hold ticks")
    held = robot.applied_since(n)
    assert all(np.array_equal(a, held[-1]) for a in held[1:])
    assert np.isfinite(np.asarray(held)).all()
    assert len(agent.log.executed()) <= n_exec + 1  # at most the tick that was running
    assert agent.rejected == 1


def test_clamps_fast_chunk_to_speed_limit(agent, link_server) -> None:
    link_server.push(chunk_msg(np.full((5, 14), 1.0, dtype=np.float32), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) == 5, what="executed")
    cmds = np.array([r.command for r in agent.log.executed()])
    assert np.all(np.abs(np.diff(cmds, axis=0)) <= 0.1 + 1e-5)
    assert all(r.clamped for r in agent.log.executed())


def test_holds_when_link_lost_and_reconnects(agent, robot, link_server) -> None:
    link_server.push(chunk_msg(ramp(400, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 3, what="running")
    link_server.kill()
    _wait_for(lambda: not agent.link.connected, what="link down")
    n_exec = len(agent.log.executed())
    n = len(robot.applied)
    _wait_for(lambda: len(robot.applied) >= n + 5, what="hold ticks")
    held = robot.applied_since(n)
    assert all(np.array_equal(a, held[-1]) for a in held[1:])
    assert len(agent.log.executed()) <= n_exec + 1
    (hold,) = agent.holds
    assert hold.cause == "cleared" and hold.hold_tick == hold.last_tick + 1
    assert [r.kind for r in agent.links] == ["up", "lost"] and agent.links[1].time <= hold.hold_time
    link_server.start()  # the orchestrator comes back on the same port
    _wait_for(lambda: link_server.streams >= 2 and agent.link.connected, timeout=10, what="reconnect")
    _wait_for(lambda: len(link_server.of_kind("hello")) == 2, what="second hello")
    _wait_for(lambda: len(link_server.of_kind("observation")) > 0, what="observations after reconnect")
    assert len(agent.buffer) == 0
    assert agent.link.connections == 2


def test_reset_robot_flushes_resets_and_reports(agent, robot, link_server) -> None:
    link_server.push(chunk_msg(ramp(100, start=0.2, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 2, what="running")
    link_server.push(agent_pb2.AgentDown(reset=agent_pb2.ResetRobot(epoch=3)))
    _wait_for(lambda: link_server.reports(Report.RESET_DONE), what="RESET_DONE")
    assert link_server.reports(Report.RESET_DONE)[0].epoch == 3
    assert robot.resets == 1
    assert agent.buffer.floor_epoch == 3
    np.testing.assert_allclose(agent.hold_target, robot.spec.home)


def test_start_episode_reports(agent, robot, link_server) -> None:
    link_server.push(agent_pb2.AgentDown(start=agent_pb2.StartEpisode(scenario="fallen", seed=4)))
    _wait_for(lambda: link_server.reports(Report.EPISODE_STARTED), what="EPISODE_STARTED")
    assert robot.episodes == [("fallen", 4)]
    link_server.push(agent_pb2.AgentDown(start=agent_pb2.StartEpisode(scenario="nowhere", seed=0)))
    _wait_for(lambda: link_server.reports(Report.COMMAND_FAILED), what="COMMAND_FAILED")
    assert "unknown scenario" in link_server.reports(Report.COMMAND_FAILED)[0].detail


def test_stop_holds(agent, robot, link_server) -> None:
    link_server.push(chunk_msg(ramp(200, step=0.001), epoch=1))
    _wait_for(lambda: len(agent.log.executed()) >= 2, what="running")
    link_server.push(agent_pb2.AgentDown(stop=agent_pb2.Stop(reason="operator")))
    _wait_for(lambda: len(agent.buffer) == 0, what="buffer cleared")
    assert len(agent.log.executed()) < 50


def test_mailbox_is_latest_only() -> None:
    client = AgentLinkClient(LinkConfig(), agent_pb2.AgentHello(robot_id="x"), on_message=lambda d: None)
    for seq in (1, 2, 3):
        client.offer_observation(agent_pb2.AgentUp(observation=pb.Observation(seq=seq)))
    with pytest.raises(ValueError, match="observation"):
        client.offer_observation(agent_pb2.AgentUp(hello=agent_pb2.AgentHello()))
    assert client.observations_replaced == 2
    stream = client._requests(client._stream_id)
    assert next(stream).WhichOneof("msg") == "hello"
    assert next(stream).observation.seq == 3
    assert client.mailbox_empty()


def test_log_file(robot, link_server, tmp_path) -> None:
    path = tmp_path / "ticks.jsonl"
    a = Agent(robot, AgentConfig(log_path=path, link=LinkConfig(target=link_server.target)))
    a.start()
    _wait_for(lambda: link_server.of_kind("hello"), what="hello")
    link_server.push(chunk_msg(ramp(3), epoch=7))
    _wait_for(lambda: len(a.log.executed()) == 3, what="executed")
    a.stop()
    import json

    rows = [json.loads(line) for line in path.read_text().splitlines()]
    executed = [r for r in rows if r["type"] == "tick" and not r["held"]]
    assert [r["epoch"] for r in executed] == [7, 7, 7]
    assert len(executed[0]["command"]) == 14
    kinds = {r["type"] for r in rows}
    assert {"link", "chunk", "hold"} <= kinds  # the link came up, the chunk arrived, and its end began a hold
    hold = next(r for r in rows if r["type"] == "hold")
    assert hold["cause"] == "exhausted" and hold["hold_tick"] == hold["last_tick"] + 1


def _running_agent(robot, link_server) -> Agent:
    a = Agent(robot, AgentConfig(link=LinkConfig(target=link_server.target), stats_every_s=0.2))
    a.start()
    _wait_for(lambda: link_server.of_kind("hello"), what="hello")
    return a


def test_slow_camera_does_not_slow_the_execute_loop(link_server, kinematic_robot) -> None:
    a = _running_agent(kinematic_robot(observe_cost_s=0.3), link_server)
    try:
        link_server.push(chunk_msg(ramp(100, step=0.001), epoch=1))
        _wait_for(lambda: len(a.log.executed()) >= 30, what="30 actions")
        periods = list(a.stats.periods)[-25:]
        assert max(periods) < 0.2 and abs(float(np.median(periods)) - 0.05) < 0.01
        assert a.stats.overruns <= len(a.stats.periods) // 10
    finally:
        a.stop()


def test_overruns_are_counted_without_catch_up_bursts(link_server, kinematic_robot) -> None:
    a = _running_agent(kinematic_robot(apply_cost_s=0.12), link_server)  # every tick takes 2.4 periods
    try:
        _wait_for(lambda: len(a.robot.applied) >= 6, what="actuated ticks")
        _wait_for(lambda: a.stats.overruns >= 5, what="overruns")
        periods = list(a.stats.periods)[-4:]
        assert min(periods) > 0.1  # late ticks are not followed by immediate catch-up ticks
        _wait_for(lambda: any(r.control.overruns for r in link_server.reports(Report.CONTROL_STATS)),
                  what="overruns reported")
    finally:
        a.stop()


def test_lockstep_agent_executes_one_tick_per_step(robot, link_server) -> None:
    """The simulated clock: one observation per tick, nothing executed before the Step of that tick, a reset between
    ticks followed by a new observation of the same tick."""
    import time

    config = AgentConfig(robot_id="sim-0", robot_kind="kinematic", lockstep=True,
                         link=LinkConfig(target=link_server.target, backoff_initial_s=0.05, connect_timeout_s=0.5))
    a = Agent(robot, config)
    a.start()
    try:
        _wait_for(lambda: link_server.of_kind("hello") and link_server.of_kind("observation"), what="first frame")
        assert link_server.of_kind("hello")[0].lockstep
        link_server.push(agent_pb2.AgentDown(start=agent_pb2.StartEpisode(scenario="ordered", seed=1)))
        _wait_for(lambda: link_server.reports(Report.EPISODE_STARTED), what="EPISODE_STARTED")
        _wait_for(lambda: len(link_server.of_kind("observation")) == 2, what="the frame of tick 0")
        applied = len(robot.applied)
        link_server.push(chunk_msg(ramp(5), epoch=1, seq=link_server.latest_observation().seq))
        time.sleep(0.3)
        assert len(robot.applied) == applied and len(link_server.of_kind("observation")) == 2  # no Step, no tick
        for tick in range(3):
            assert link_server.latest_observation().tick == tick
            link_server.push(agent_pb2.AgentDown(step=agent_pb2.Step(tick=tick)))
            _wait_for(lambda t=tick: link_server.latest_observation().tick == t + 1, what=f"the frame of {tick + 1}")
        assert len(robot.applied) == applied + 3
        np.testing.assert_allclose(robot.applied[-1], ramp(5)[2])  # the chunk's first three actions, in order
        assert link_server.latest_observation().actions_buffered == 2
        frames = len(link_server.of_kind("observation"))
        link_server.push(agent_pb2.AgentDown(reset=agent_pb2.ResetRobot(epoch=2)))
        _wait_for(lambda: len(link_server.of_kind("observation")) == frames + 1, what="the frame after the reset")
        assert link_server.reports(Report.RESET_DONE) and link_server.latest_observation().tick == 3
        assert robot.resets == 1 and len(robot.applied) == applied + 3
    finally:
        a.stop()
