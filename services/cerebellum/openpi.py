"""The ``openpi`` Cerebellum backend: each ``Act`` forwarded to an openpi policy server (pi0 / pi0.5 on a GPU
host, ``scripts/serve_policy.py`` of openpi) over openpi's websocket protocol: the server sends its metadata on
connect, then answers each msgpack-numpy observation with a msgpack-numpy ``{"actions": (H, 14), ...}``.

The observation is the one openpi's ALOHA policies read: ``state`` (14,), ``images`` keyed by camera in CHW uint8
(resized to ``model_image_size``), and ``prompt`` = the subtask. Packing is openpi-client's ``msgpack_numpy``; the
connection is websockets' own, because openpi-client 0.1.2's ``WebsocketClientPolicy`` has no receive timeout. A
server that is down, slow or hangs up answers UNAVAILABLE (the orchestrator holds the robot and retries with
backoff, as for any model server), and the next call reconnects; a malformed reply is INTERNAL.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from openpi_client import msgpack_numpy
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

from services.cerebellum.backend import DEFAULT_HORIZON, MAX_HORIZON, CerebellumBackend
from services.common.backend import BackendOptions, BackendUnavailable, Card
from trisystem import vocabulary
from trisystem.observation import RobotObservation
from trisystem.views import CAMERAS


@dataclass(frozen=True)
class OpenpiOptions(BackendOptions):
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str = ""
    timeout_s: float = 5.0  # one inference; a GPU pi0.5 answers in ~0.1 s
    connect_timeout_s: float = 10.0
    horizon: int = DEFAULT_HORIZON  # the chunk length served when a request asks for none
    image_size: int = 224  # the camera frames the robot sends
    model_image_size: int = 224  # what the policy is given (openpi's ALOHA policies take 224²)

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise ValueError(f"option horizon={self.horizon}: must be in 1..{MAX_HORIZON}")
        if self.timeout_s <= 0 or self.connect_timeout_s <= 0:
            raise ValueError("options timeout_s and connect_timeout_s must be > 0")


def aloha_observation(obs: RobotObservation, prompt: str, size: int) -> dict[str, Any]:
    """The observation dict of openpi's ALOHA policies: state, CHW uint8 images by camera, the prompt."""
    images = {}
    for cam in CAMERAS:
        frame = obs.images[cam]
        if frame.shape[:2] != (size, size):
            frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
        images[cam] = np.ascontiguousarray(frame.transpose(2, 0, 1))
    return {"state": np.asarray(obs.state, np.float32), "images": images, "prompt": prompt}


def chunk_from_reply(reply: Any, horizon: int, action_dim: int = 14) -> np.ndarray:
    """The first ``horizon`` rows of a reply's ``actions`` (the last row held if it has fewer); ``RuntimeError``
    for a reply that is not a finite (N, action_dim) array."""
    if isinstance(reply, str):
        raise RuntimeError(f"openpi server error: {reply[:500]}")
    actions = np.asarray(reply.get("actions") if isinstance(reply, dict) else None)
    if actions.ndim != 2 or actions.shape[1] != action_dim or not len(actions):
        raise RuntimeError(f"openpi reply has no (N, {action_dim}) 'actions' (got shape {actions.shape})")
    if not np.isfinite(actions).all():
        raise RuntimeError("openpi reply has NaN or inf actions")
    idx = np.minimum(np.arange(horizon), len(actions) - 1)
    return actions[idx].astype(np.float32)


class OpenpiCerebellum(CerebellumBackend):
    """A_t from a remote openpi policy; reads no privileged truth."""

    name = "openpi"
    Options = OpenpiOptions
    options: OpenpiOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self._conn: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._packer = msgpack_numpy.Packer()

    @property
    def uri(self) -> str:
        return f"ws://{self.options.host}:{self.options.port}"

    def _connect(self) -> ClientConnection:
        if self._conn is None:
            headers = {"Authorization": f"Api-Key {self.options.api_key}"} if self.options.api_key else None
            try:
                # entered by hand: the connection outlives this call and is closed by ``_drop``
                conn = connect(self.uri, compression=None, max_size=None, additional_headers=headers,
                               open_timeout=self.options.connect_timeout_s).__enter__()
                self.metadata = msgpack_numpy.unpackb(conn.recv(timeout=self.options.connect_timeout_s))
            except (OSError, TimeoutError, WebSocketException) as e:
                raise BackendUnavailable(f"openpi server at {self.uri} unreachable: {type(e).__name__}: {e}") from e
            self._conn = conn
        return self._conn

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def load(self) -> None:
        self._connect()

    def warmup(self) -> None:
        size = self.options.image_size
        obs = RobotObservation(images={c: np.zeros((size, size, 3), np.uint8) for c in CAMERAS},
                               state=np.zeros(14, np.float32))
        self.act(obs, self.vocab.subtasks[0].text, self.options.horizon)

    def card(self) -> Card:
        meta = {str(k): str(v) for k, v in self.metadata.items() if isinstance(v, (str, int, float, bool))}
        return Card(backend=self.name, cameras=CAMERAS, image_size=self.options.image_size,
                    horizon=self.options.horizon, task=self.vocab.task,
                    checkpoint_sha256=meta.get("checkpoint_sha256", ""),
                    extra={"upstream": self.uri, "model_image_size": str(self.options.model_image_size),
                           **{f"upstream_{k}": v for k, v in meta.items()}})

    def act(self, obs: RobotObservation, subtask: str, horizon: int) -> np.ndarray:
        message = self._packer.pack(aloha_observation(obs, subtask, self.options.model_image_size))
        conn = self._connect()
        try:
            conn.send(message)
            raw = conn.recv(timeout=self.options.timeout_s)
        except (OSError, TimeoutError, WebSocketException) as e:
            self._drop()  # the next call reconnects
            raise BackendUnavailable(f"openpi server at {self.uri}: {type(e).__name__}: {e}") from e
        return chunk_from_reply(raw if isinstance(raw, str) else msgpack_numpy.unpackb(raw), horizon)
