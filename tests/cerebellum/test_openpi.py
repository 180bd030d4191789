"""openpi's protocol both ways: this project's flow policy served to openpi's own client
(``trisystem serve openpi-compat``), and the ``openpi`` Cerebellum backend forwarding Act to such a server."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import grpc
import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from services.cerebellum.openpi_compat import serve
from services.common.testing import serve_in_thread
from trisystem import vocabulary
from trisystem.codec import chunk_from_proto, observation_to_proto
from trisystem.observation import RobotObservation
from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc, common_pb2
from trisystem.views import CAMERAS

G = vocabulary.load().subtasks[0].text


@contextmanager
def compat_server(checkpoint: Path, port: int = 0) -> Iterator[int]:
    """``openpi-compat`` on a loopback port (a free one when 0), in a thread of its own."""
    loop = asyncio.new_event_loop()
    ready: list[int] = []
    started = threading.Event()
    stop = asyncio.Event()

    def on_ready(p: int) -> None:
        ready.append(p)
        started.set()

    thread = threading.Thread(target=loop.run_until_complete, args=(serve(checkpoint, "127.0.0.1", port, on_ready,
                                                                          stop),), daemon=True)
    thread.start()
    assert started.wait(60), "openpi-compat did not start"
    try:
        yield ready[0]
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        loop.close()


def _aloha_obs(prompt: str = G) -> dict:
    rng = np.random.default_rng(0)
    return {"state": np.zeros(14, np.float32), "prompt": prompt,
            "images": {c: rng.integers(0, 255, (3, 224, 224), dtype=np.uint8) for c in CAMERAS}}


def test_openpi_client_drives_our_policy(checkpoint: Path) -> None:
    with compat_server(checkpoint) as port:
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        meta = client.get_server_metadata()
        assert meta["policy"] == "trisystem-flow" and meta["action_horizon"] == 10
        reply = client.infer(_aloha_obs())
        assert reply["actions"].shape == (10, 14) and np.isfinite(reply["actions"]).all()
        assert reply["policy_timing"]["infer_ms"] > 0
        with pytest.raises(RuntimeError, match="not a subtask"):
            client.infer(_aloha_obs("fly to the moon"))  # answered with the error's text, then closed


def _act(stub: cerebellum_pb2_grpc.CerebellumStub, epoch: int) -> common_pb2.ActionChunk:
    rng = np.random.default_rng(epoch)
    obs = RobotObservation(images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMERAS},
                           state=np.zeros(14, np.float32))
    req = cerebellum_pb2.ActRequest(subtask=G, epoch=epoch, horizon=8)
    observation_to_proto(obs, robot_id="r0", seq=epoch, capture_time=0.0, out=req.observation)
    return stub.Act(req, timeout=20)


def test_the_openpi_backend_forwards_act_and_recovers_from_a_lost_server(checkpoint: Path) -> None:
    upstream = ExitStack()
    port = upstream.enter_context(compat_server(checkpoint))
    with serve_in_thread("cerebellum", "openpi", {"port": str(port), "timeout_s": "10"}) as srv:
        channel = grpc.insecure_channel(srv.address, options=[("grpc.max_send_message_length", 1 << 24)])
        stub = cerebellum_pb2_grpc.CerebellumStub(channel)
        card = stub.Describe(common_pb2.DescribeRequest(), timeout=5)
        assert card.backend == "openpi" and card.extra["upstream_policy"] == "trisystem-flow"
        assert card.reads_privileged is False
        chunk = _act(stub, 1)
        assert chunk_from_proto(chunk).shape == (8, 14) and chunk.epoch == 1
        upstream.close()  # the upstream is gone: Act is UNAVAILABLE (the orchestrator retries it)
        with pytest.raises(grpc.RpcError) as down:
            _act(stub, 2)
        assert down.value.code() == grpc.StatusCode.UNAVAILABLE and "openpi server" in down.value.details()
        with compat_server(checkpoint, port):  # back on the same port: the next call reconnects
            assert chunk_from_proto(_act(stub, 3)).shape == (8, 14)
        channel.close()
