"""The Critic's gRPC servicer: ``Evaluate`` (a progress bin or ``<aci>`` for the active subtask) and ``Describe``."""

from __future__ import annotations

import grpc

from services.common.requests import check_subtask
from services.common.server import ModelClock, ModelServicer, ServiceDefinition
from services.critic.backend import BACKENDS, CriticBackend
from trisystem import defaults
from trisystem.codec import verdict_to_proto
from trisystem.v1 import critic_pb2, critic_pb2_grpc


class CriticServicer(ModelServicer, critic_pb2_grpc.CriticServicer):
    """Validates an ``EvaluateRequest`` and asks the backend for its verdict."""

    _backend: CriticBackend

    async def Evaluate(self, request: critic_pb2.EvaluateRequest,
                       context: grpc.aio.ServicerContext) -> critic_pb2.EvaluateResponse:
        return await self._server.unary(context, "Evaluate", lambda clock: self._evaluate(request, clock))

    def _evaluate(self, request: critic_pb2.EvaluateRequest, clock: ModelClock) -> critic_pb2.EvaluateResponse:
        obs = self._server.decode_observation(request)
        subtask = check_subtask(request.subtask, self._server.vocab)
        with clock:
            verdict = self._backend.evaluate(obs, subtask)
        return critic_pb2.EvaluateResponse(verdict=verdict_to_proto(verdict, self._server.card.bins),
                                           model_seconds=clock.seconds)



SERVICE = ServiceDefinition(
    name="critic",
    descriptor=critic_pb2.DESCRIPTOR.services_by_name["Critic"],
    registry=BACKENDS,
    backend_type=CriticBackend,
    make_servicer=CriticServicer,
    default_port=defaults.CRITIC_PORT,
    default_backend="oracle",
)
