"""Small parts of the orchestrator: the event hub, the run recorder, the agent link."""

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
