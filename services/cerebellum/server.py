"""The Cerebellum's gRPC servicer: ``Act`` (an H-step action chunk for the active subtask) and ``Describe``."""

from __future__ import annotations

import grpc
import numpy as np

from services.cerebellum.backend import BACKENDS, MAX_HORIZON, CerebellumBackend
from services.common.requests import RequestError, check_subtask
from services.common.server import ModelClock, ModelServicer, ServiceDefinition
from trisystem import defaults
from trisystem.codec import chunk_to_proto
from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc, common_pb2


class CerebellumServicer(ModelServicer, cerebellum_pb2_grpc.CerebellumServicer):
    """Validates an ``ActRequest``, asks the backend for a chunk, checks and encodes it."""

    _backend: CerebellumBackend

    async def Act(self, request: cerebellum_pb2.ActRequest,
                  context: grpc.aio.ServicerContext) -> common_pb2.ActionChunk:
        return await self._server.unary(context, "Act", lambda clock: self._act(request, clock))

    def _act(self, request: cerebellum_pb2.ActRequest, clock: ModelClock) -> common_pb2.ActionChunk:
        card = self._server.card
        obs = self._server.decode_observation(request)
        # The single-system baseline sends the global instruction instead of a subtask (paper §4).
        subtask = check_subtask(request.subtask, self._server.vocab, allow_instruction=True)
        horizon = int(request.horizon) or card.horizon
        if not 1 <= horizon <= MAX_HORIZON:
            raise RequestError(f"horizon {horizon} outside 1..{MAX_HORIZON}")
        with clock:
            actions = self._backend.act(obs, subtask, horizon)
        actions = _checked_chunk(actions, horizon, card.action_dim)
        return chunk_to_proto(actions, epoch=request.epoch, observation_seq=request.observation.seq,
                              dt=1.0 / card.control_hz, model_seconds=clock.seconds, subtask=subtask)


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
    grpc_name=cerebellum_pb2.DESCRIPTOR.services_by_name["Cerebellum"].full_name,
    registry=BACKENDS,
    backend_type=CerebellumBackend,
    make_servicer=CerebellumServicer,
    add_servicer=cerebellum_pb2_grpc.add_CerebellumServicer_to_server,
    default_port=defaults.CEREBELLUM_PORT,
    default_backend="scripted",
)
