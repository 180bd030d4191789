"""The Cerebellum's gRPC servicer: ``Act`` (an H-step action chunk for the active subtask) and ``Describe``.

Concurrent ``Act`` calls (several robots on one server) are batched: every call joins a pending list, and the
first of them that the model worker reaches runs all pending calls as one ``act_batch``; the others then find
their chunk ready. Nothing waits to fill a batch, so a lone robot pays nothing for it.
"""

from __future__ import annotations

import collections
import hashlib
import threading
from dataclasses import dataclass

import grpc
import numpy as np

from services.cerebellum.backend import BACKENDS, MAX_HORIZON, ActInput, CerebellumBackend
from services.common.requests import RequestError, check_subtask
from services.common.server import ModelClock, ModelServer, ModelServicer, ServiceDefinition
from trisystem import defaults
from trisystem.codec import chunk_to_proto
from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc, common_pb2

MAX_BATCH = 16


@dataclass
class _Pending:
    """One ``Act`` call waiting for its chunk (or its error)."""

    request: cerebellum_pb2.ActRequest
    done: bool = False
    chunk: common_pb2.ActionChunk | None = None
    error: Exception | None = None
    seconds: float = 0.0


def request_seed(request: cerebellum_pb2.ActRequest) -> int:
    """The sampling seed of a request: the caller's ``sample_seed`` when it sets one, else a hash of robot, epoch
    and observation seq."""
    if request.sample_seed:
        return request.sample_seed & 0x7FFFFFFF
    key = f"{request.observation.robot_id}|{request.epoch}|{request.observation.seq}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") & 0x7FFFFFFF


class CerebellumServicer(ModelServicer, cerebellum_pb2_grpc.CerebellumServicer):
    """Validates ``ActRequest``s, asks the backend for their chunks (batched), checks and encodes them."""

    _backend: CerebellumBackend

    def __init__(self, server: ModelServer) -> None:
        super().__init__(server)
        self._pending: list[_Pending] = []
        self._lock = threading.Lock()
        # The last batches the model ran (what the benchmark and tests read); bounded: a server runs for days.
        self.batch_sizes: collections.deque[int] = collections.deque(maxlen=10_000)

    async def Act(self, request: cerebellum_pb2.ActRequest,
                  context: grpc.aio.ServicerContext) -> common_pb2.ActionChunk:
        entry = _Pending(request)
        with self._lock:
            self._pending.append(entry)
        try:
            return await self._server.unary(context, "Act", lambda clock: self._act(entry, clock))
        finally:
            with self._lock:
                if entry in self._pending:  # expired or cancelled before the model reached it
                    self._pending.remove(entry)

    def _act(self, entry: _Pending, clock: ModelClock) -> common_pb2.ActionChunk:
        """On the model worker: run every pending call if this one has not run yet, then answer this one."""
        if not entry.done:
            with self._lock:
                batch = [entry] + [e for e in self._pending if e is not entry][:MAX_BATCH - 1]
                for e in batch:
                    self._pending.remove(e)
            self._run(batch)
        clock.seconds = entry.seconds
        if entry.error is not None:
            # Handed over, not kept: the error's traceback holds this frame, so an entry or a local that still held
            # the error would make a cycle keeping the request (450 kB) until a full garbage collection. Fuzzed,
            # that was 23 MiB of rejected requests after 1800 of them.
            error, entry.error = entry.error, None
            try:
                raise error
            finally:
                del error
        assert entry.chunk is not None
        return entry.chunk

    def _run(self, batch: list[_Pending]) -> None:
        card = self._server.card
        valid: list[tuple[_Pending, ActInput]] = []
        for e in batch:
            try:
                valid.append((e, self._decode(e.request)))
            except ValueError as err:
                e.error, e.done = err, True
        if valid:
            self.batch_sizes.append(len(valid))
            clock = ModelClock()
            try:
                with clock:
                    chunks = self._backend.act_batch([i for _, i in valid])
                if len(chunks) != len(valid):
                    raise RuntimeError(f"backend returned {len(chunks)} chunks for {len(valid)} requests")
                for (e, item), actions in zip(valid, chunks, strict=True):
                    e.chunk = chunk_to_proto(_checked_chunk(actions, item.horizon, card.action_dim),
                                             epoch=e.request.epoch, observation_seq=e.request.observation.seq,
                                             dt=1.0 / card.control_hz, model_seconds=clock.seconds,
                                             subtask=item.subtask)
            except Exception as err:  # the whole batch failed: each caller gets the error
                for e, _ in valid:
                    e.error = err
            for e, _ in valid:
                e.seconds, e.done = clock.seconds, True

    def _decode(self, request: cerebellum_pb2.ActRequest) -> ActInput:
        card = self._server.card
        obs = self._server.decode_observation(request)
        # The single-system baseline sends the global instruction instead of a subtask (paper §4).
        subtask = check_subtask(request.subtask, self._server.vocab, allow_instruction=True)
        horizon = int(request.horizon) or card.horizon
        if not 1 <= horizon <= MAX_HORIZON:
            raise RequestError(f"horizon {horizon} outside 1..{MAX_HORIZON}")
        return ActInput(obs, subtask, horizon, request_seed(request))


def _checked_chunk(actions: np.ndarray, horizon: int, action_dim: int) -> np.ndarray:
    """The backend's chunk as float32, or ``RuntimeError`` (INTERNAL: a backend bug, not a bad request)."""
    a = np.asarray(actions)
    if a.shape != (horizon, action_dim):
        raise RuntimeError(f"backend returned a chunk of shape {a.shape}, ({horizon}, {action_dim}) expected")
    if not np.isfinite(a).all():
        raise RuntimeError("backend returned a chunk with NaN or inf")
    return a.astype(np.float32, copy=False)


SERVICE = ServiceDefinition(
    name="cerebellum",
    descriptor=cerebellum_pb2.DESCRIPTOR.services_by_name["Cerebellum"],
    registry=BACKENDS,
    backend_type=CerebellumBackend,
    make_servicer=CerebellumServicer,
    default_port=defaults.CEREBELLUM_PORT,
    default_backend="scripted",
)
