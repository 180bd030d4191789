"""The Brain's gRPC servicer: ``Plan`` (next subtask from O_t, l, m) and ``Describe``."""

from __future__ import annotations

import grpc

from services.brain.backend import BACKENDS, BrainBackend
from services.common.requests import check_instruction, check_memory
from services.common.server import ModelClock, ModelServicer, ServiceDefinition
from trisystem import defaults
from trisystem.v1 import brain_pb2, brain_pb2_grpc


class BrainServicer(ModelServicer, brain_pb2_grpc.BrainServicer):
    """Validates a ``PlanRequest`` and asks the backend for the next subtask."""

    _backend: BrainBackend

    async def Plan(self, request: brain_pb2.PlanRequest, context: grpc.aio.ServicerContext) -> brain_pb2.PlanResponse:
        return await self._server.unary(context, "Plan", lambda clock: self._plan(request, clock))

    def _plan(self, request: brain_pb2.PlanRequest, clock: ModelClock) -> brain_pb2.PlanResponse:
        obs = self._server.decode_observation(request)
        instruction = check_instruction(request.instruction)
        memory = check_memory(request.memory, self._server.vocab)
        with clock:
            subtask = self._backend.plan(obs, instruction, memory)
        return brain_pb2.PlanResponse(subtask=subtask, model_seconds=clock.seconds)


SERVICE = ServiceDefinition(
    name="brain",
    descriptor=brain_pb2.DESCRIPTOR.services_by_name["Brain"],
    registry=BACKENDS,
    backend_type=BrainBackend,
    make_servicer=BrainServicer,
    default_port=defaults.BRAIN_PORT,
    default_backend="oracle",
)
