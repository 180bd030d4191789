"""Small parts of the orchestrator: the event hub, the run recorder, the agent link, the evaluator's end rule."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest

from orchestrator.events import EventHub
from orchestrator.link import RobotLink
from orchestrator.recorder import RunRecorder
from orchestrator.session_config import SessionConfig
from orchestrator.tally import EpisodeTally
from trisystem.v1 import agent_pb2, common_pb2


def test_event_hub_filters_and_drops_oldest_for_slow_subscribers() -> None:
    async def main() -> None:
        hub = EventHub(queue_size=3)
        got: list[dict[str, object]] = []
        it = hub.subscribe("a")
        first = asyncio.ensure_future(anext(it))
        await asyncio.sleep(0)  # the subscription is registered once the generator runs
        assert hub.subscribers == 1
        for i in range(10):
            hub.publish({"task": "a" if i % 2 == 0 else "b", "i": i})
        got.append(await first)
        hub.close()
        got += [e async for e in it]
        assert [e["i"] for e in got] == [4, 6, 8]  # "b" filtered, 0 and 2 pushed out of a queue of 3
        assert hub.subscribers == 0
    asyncio.run(main())


def test_event_hub_backlog_comes_first_and_nothing_falls_between() -> None:
    async def main() -> None:
        hub = EventHub()
        kept = [{"task": "a", "seq": 1}, {"task": "a", "seq": 2}]

        def backlog() -> list[dict[str, object]]:
            hub.publish({"task": "a", "seq": 99})  # published before the snapshot is read: the queue has it
            return list(kept)

        it = hub.subscribe("a", backlog=backlog)
        first = await anext(it)
        hub.publish({"task": "a", "seq": 3})
        hub.close()
        got = [first] + [e async for e in it]
        assert [e["seq"] for e in got] == [1, 2, 99, 3]
    asyncio.run(main())


def test_recorder_writes_json_lines_and_summary(tmp_path: Path) -> None:
    frames: list[float] = []

    class Sink:
        def add(self, t: float, frame: np.ndarray) -> None:
            frames.append(t)

        def close(self) -> None:
            frames.append(-1.0)

    finalized: list[Path] = []
    rec = RunRecorder(tmp_path / "run", Sink(), finalize=finalized.append)
    rec.record({"type": "verdict", "t": 0.1, "value": float("nan"), "nested": {"v": float("inf")}})
    rec.frame(0.1, np.zeros((4, 4, 3), np.uint8))
    rec.finish({"outcome": "succeeded", "v": -math.inf})
    rec.record({"type": "late"})  # after finish: ignored
    lines = (tmp_path / "run" / "trace.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [{"type": "verdict", "t": 0.1, "value": None, "nested": {"v": None}}]
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == {"outcome": "succeeded", "v": None}
    assert frames == [0.1, -1.0] and finalized == [tmp_path / "run"]


def test_link_tracks_the_highest_epoch() -> None:
    async def main() -> None:
        link = RobotLink(agent_pb2.AgentHello(robot_id="r"))
        link.deliver_observation(common_pb2.Observation(epoch_executing=4))
        link.send(agent_pb2.AgentDown(flush=agent_pb2.Flush(epoch=7)))
        link.deliver_report(agent_pb2.AgentReport(kind=agent_pb2.AgentReport.BUFFER_EMPTY, epoch=5))
        assert link.epoch == 7
        link.close()
        assert [m async for m in link.outgoing()] == [agent_pb2.AgentDown(flush=agent_pb2.Flush(epoch=7))]
        with pytest.raises(ValueError, match="robot_id"):
            RobotLink(agent_pb2.AgentHello())
    asyncio.run(main())


def test_evaluator_ends_an_episode_once_the_twin_showed_it_done_long_enough() -> None:
    def obs(t: float, success: bool, push: float | None = None) -> common_pb2.Observation:
        o = common_pb2.Observation(privileged=common_pb2.PrivilegedTruth(sim_time=t, task_success=success))
        if push is not None:
            o.privileged.push_time = push
        return o

    tally = EpisodeTally(scene_ready=True)
    seen = []
    for t, done, push in ((1.0, False, None), (2.0, False, 1.5), (10.0, True, 1.5), (11.0, True, 1.5),
                          (11.5, False, 1.5), (12.0, True, 1.5), (14.9, True, 1.5), (15.0, True, 1.5)):
        o = obs(t, done, push)
        change = tally.twin_change(o.privileged)
        seen.append((change and change["push_time"], tally.evaluator_end(o, 3.0), tally.evaluator_end(o, None)))
    assert [s[0] for s in seen[:3]] == [None, 1.5, 1.5]  # the push is part of the twin's account
    assert [s[1] is not None for s in seen] == [False] * 7 + [True]  # success lapsed at 11.5: counted from 12.0
    assert all(s[2] is None for s in seen) and seen[-1][1].startswith("the evaluator")
    with pytest.raises(ValueError, match="charge"):
        SessionConfig(charge="sometimes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="critic_every"):
        SessionConfig(critic_every=0)
