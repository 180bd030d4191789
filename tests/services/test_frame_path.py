"""The frame path: each model server is sent the frames of the cameras its ``Describe`` card names, no more, by
the orchestrator's real clients against real servers on loopback."""

from __future__ import annotations

import asyncio

from service_doubles import HalfwayCritic, HoldCerebellum, observation

from orchestrator.clients import Endpoints, ModelClients
from orchestrator.frames import frame_bytes, only_cameras
from orchestrator.metrics import FRAME_BYTES
from services.common.backend import Card
from services.common.testing import serve_in_thread
from trisystem.progress import BINS
from trisystem.v1 import common_pb2
from trisystem.views import CAMERAS


class HeadCameraCritic(HalfwayCritic):
    """Reads the head camera only, and keeps the cameras of every observation it was sent."""

    name = "head-camera"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.received: list[tuple[str, ...]] = []

    def card(self) -> Card:
        return Card(backend=self.name, bins=BINS, cameras=("cam_high",))

    def evaluate(self, obs, subtask):  # noqa: ANN001, ANN201 - the interface's signature
        self.received.append(tuple(sorted(obs.images)))
        return super().evaluate(obs, subtask)


class BlindCerebellum(HoldCerebellum):
    """Reads no camera (as the twin's scripted expert), and keeps what it was sent."""

    name = "blind"

    def __init__(self, options: dict[str, str] | None = None) -> None:
        super().__init__(options)
        self.received: list[tuple[str, ...]] = []

    def card(self) -> Card:
        return Card(backend=self.name, cameras=(), horizon=10)

    def act(self, obs, subtask, horizon):  # noqa: ANN001, ANN201 - the interface's signature
        self.received.append(tuple(sorted(obs.images)))
        return super().act(obs, subtask, horizon)


def test_only_cameras_keeps_every_other_field() -> None:
    obs = observation(size=8)
    obs.actions_buffered, obs.epoch_executing, obs.tick = 3, 4, 5
    obs.privileged.sim_time = 1.5
    kept = only_cameras(obs, frozenset({"cam_left_wrist"}))
    assert [i.camera for i in kept.images] == ["cam_left_wrist"]
    for field in common_pb2.Observation.DESCRIPTOR.fields:  # a field added to the message must be carried too
        if field.name != "images":
            assert getattr(kept, field.name) == getattr(obs, field.name), field.name
    assert only_cameras(obs, None) is obs and only_cameras(obs, frozenset(CAMERAS)) is obs
    assert frame_bytes(kept) == 8 * 8 * 3 and frame_bytes(obs) == 3 * 8 * 8 * 3


def test_each_server_gets_the_cameras_of_its_card() -> None:
    critic, cerebellum = HeadCameraCritic(), BlindCerebellum()
    with serve_in_thread("critic", critic) as c, serve_in_thread("cerebellum", cerebellum) as b:
        async def calls() -> None:
            clients = ModelClients(Endpoints(critic=c.address, cerebellum=b.address))
            try:
                for seq in (1, 2):
                    await clients.evaluate(observation(seq=seq), "pick and place the large bowl", robot="frames")
                    await clients.act(observation(seq=seq), "pick and place the large bowl", 1, robot="frames")
            finally:
                await clients.close()

        before = {link: FRAME_BYTES.labels(robot="frames", link=link)._value.get() for link in ("critic", "cerebellum")}
        asyncio.run(calls())
    assert critic.received == [("cam_high",)] * 2
    assert cerebellum.received == [()] * 2
    sent = {link: FRAME_BYTES.labels(robot="frames", link=link)._value.get() - before[link]
            for link in ("critic", "cerebellum")}
    assert sent == {"critic": 2 * 224 * 224 * 3, "cerebellum": 0}
