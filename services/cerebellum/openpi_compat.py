"""``trisystem serve openpi-compat``: this project's flow policy behind openpi's websocket protocol, so that
openpi's own clients (``openpi_client.websocket_client_policy``) and this project's ``openpi`` backend can drive it.

The protocol, as openpi's ``WebsocketPolicyServer`` speaks it: on connect the server sends its metadata
(msgpack-numpy), then answers every msgpack-numpy observation with ``{"actions": (H, 14) float32,
"policy_timing": {...}}``. The observation is openpi's ALOHA one: ``state`` (14,), ``images`` keyed by camera
(CHW or HWC uint8), ``prompt``. A bad observation is answered with the error's text and the connection closed
(1011), as openpi does.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import websockets.asyncio.server as ws_server
from openpi_client import msgpack_numpy

from services.cerebellum.flow import policy as P
from services.common.learned.checkpoint import checkpoint_sha256
from trisystem import vocabulary

log = logging.getLogger(__name__)


def observation_inputs(obs: Any, policy: P.Policy) -> tuple[dict[str, np.ndarray], np.ndarray, str]:
    """(HWC frames by camera, state, prompt) of an openpi observation; ``ValueError`` saying what is wrong."""
    if not isinstance(obs, dict):
        raise ValueError(f"observation must be a map, got {type(obs).__name__}")
    state = np.asarray(obs.get("state"), dtype=np.float32)
    if state.shape != (policy.config.state_dim,) or not np.isfinite(state).all():
        raise ValueError(f"'state' must be {policy.config.state_dim} finite numbers, got shape {state.shape}")
    images = obs.get("images")
    if not isinstance(images, dict):
        raise ValueError("'images' must map camera names to uint8 frames")
    frames = {}
    for cam in policy.config.views.cameras:
        if cam not in images:
            raise ValueError(f"'images' lacks camera {cam!r}; has {sorted(images)}")
        f = np.asarray(images[cam])
        if f.ndim == 3 and f.shape[0] == 3 and f.shape[2] != 3:
            f = f.transpose(1, 2, 0)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"camera {cam}: expected CHW or HWC uint8, got {f.shape} {f.dtype}")
        frames[cam] = np.ascontiguousarray(f)
    prompt = obs.get("prompt")
    vocab = vocabulary.load()
    if not isinstance(prompt, str) or (prompt != vocab.instruction and prompt not in vocab.all_texts):
        raise ValueError(f"'prompt' {prompt!r} is not a subtask of {vocab.task} (nor its instruction)")
    return frames, state, prompt


class CompatPolicy:
    """The flow policy answering openpi observations; one sampling seed per request, counted per connection."""

    def __init__(self, checkpoint: Path) -> None:
        self.policy = P.load(checkpoint)
        self.metadata = {"policy": "trisystem-flow", "action_horizon": self.policy.config.horizon,
                         "action_dim": self.policy.config.action_dim,
                         "checkpoint_sha256": checkpoint_sha256(checkpoint)}

    def infer(self, obs: Any, seed: int) -> dict[str, Any]:
        frames, state, prompt = observation_inputs(obs, self.policy)
        t0 = time.perf_counter()
        c = self.policy.config
        noise = torch.randn((1, c.horizon * c.action_dim), generator=torch.Generator().manual_seed(seed))
        actions = self.policy.predict(c.views.tile(frames)[None], state[None], [prompt], noise)[0]
        return {"actions": actions, "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1000}}


async def serve(checkpoint: Path, host: str, port: int, ready: Callable[[int], None] | None = None,
                stop: asyncio.Event | None = None) -> None:
    """Serve ``checkpoint`` on ``host:port`` (0: a free port, handed to ``ready``) until ``stop`` is set."""
    compat = CompatPolicy(checkpoint)
    packer = msgpack_numpy.Packer()
    loop = asyncio.get_running_loop()

    async def handler(conn: ws_server.ServerConnection) -> None:
        await conn.send(packer.pack(compat.metadata))
        count = 0
        async for message in conn:
            count += 1
            try:
                obs = msgpack_numpy.unpackb(message)
                reply = await loop.run_in_executor(None, compat.infer, obs, count)
            except Exception as e:  # what openpi's server does: the error as text, then close
                log.warning("openpi-compat: %s", e)
                await conn.send(f"{type(e).__name__}: {e}")
                await conn.close(code=1011, reason="inference failed")
                return
            await conn.send(packer.pack(reply))

    async with ws_server.serve(handler, host, port, compression=None, max_size=None) as server:
        bound = next(iter(server.sockets)).getsockname()[1]
        log.info("openpi-compat serving %s on ws://%s:%d", checkpoint, host, bound)
        if ready is not None:
            ready(bound)
        await (stop or asyncio.Event()).wait()
