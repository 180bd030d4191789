"""The one bootstrap of the three model servers (docs/architecture.md, "Model servers").

A ``ModelServer`` wraps a backend in a grpc.aio server with ``grpc.health.v1`` (NOT_SERVING until the backend
is loaded and warmed up), server reflection, ``Describe``, a Prometheus ``/metrics`` endpoint on its own port,
raised message limits, and a graceful stop. Blocking model calls run on one worker thread per server, so the
event loop keeps answering health checks while a model computes. Each service (``services/<name>/server.py``)
contributes a ``ServiceDefinition``: its gRPC servicer and its backend registry.

Status codes: a request that cannot be served as sent (bytes that do not parse, bad tensor, truncated image, unknown
camera, NaN, unknown subtask, or a backend's ``ValueError``) gets INVALID_ARGUMENT naming the problem; a request
before the backend is ready gets UNAVAILABLE; any other backend failure gets INTERNAL. A message over
``max_message_bytes`` is refused by gRPC itself with RESOURCE_EXHAUSTED, before any of this code runs.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import signal
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

import grpc
from google.protobuf.descriptor import ServiceDescriptor
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

import trisystem
from services.common.backend import Backend, BackendUnavailable, Card, NoAnswer, load_backend
from services.common.executor import WorkerThread
from services.common.metrics import ServerMetrics
from services.common.requests import decode_observation
from trisystem import defaults, vocabulary
from trisystem.observation import RobotObservation
from trisystem.tls import TLSConfig, describe
from trisystem.tls_gate import TLSGate
from trisystem.v1 import common_pb2
from trisystem.views import CAMERAS
from trisystem.vocabulary import Vocabulary
from trisystem.wire import Unparsable, generic_handler, status_details

log = logging.getLogger("trisystem.services")

R = TypeVar("R")

# Three raw 224x224x3 frames are ~450 KiB; 16 MiB leaves room for bigger frames, privileged truth and long chunks.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024

# name -> "module:ATTRIBUTE" of each service's ServiceDefinition, imported only when used.
SERVICES: dict[str, str] = {
    "brain": "services.brain.server:SERVICE",
    "cerebellum": "services.cerebellum.server:SERVICE",
    "critic": "services.critic.server:SERVICE",
}


@dataclass(frozen=True)
class ServerConfig:
    """Where and how a model server listens. ``port`` 0 picks a free port; ``metrics_port`` None means
    ``port + 1000`` (docs/architecture.md, "Processes and ports"), or a free port when ``port`` is 0."""

    host: str = "127.0.0.1"
    port: int = 0
    metrics_port: int | None = None
    metrics: bool = True
    max_message_bytes: int = MAX_MESSAGE_BYTES
    robot_cameras: tuple[str, ...] = CAMERAS  # frames from any other camera are malformed
    grace_seconds: float = 0.25  # in-flight RPCs get this long on stop; keeps SIGTERM -> exit well under 1 s
    tls: TLSConfig | None = None  # None: plaintext (loopback only); else TLS through a TLSGate on the port


@dataclass(frozen=True)
class ServiceDefinition:
    """What one of the three services adds to the bootstrap."""

    name: str  # "brain", "cerebellum", "critic"
    descriptor: ServiceDescriptor  # the proto service, e.g. trisystem.v1.Brain
    registry: dict[str, str]  # backend name -> "module:Class"
    backend_type: type  # the service's backend interface (an ABC, so not type[Backend] for mypy)
    make_servicer: Callable[[ModelServer], Any]  # an object with one coroutine method per RPC of ``descriptor``
    default_port: int
    default_backend: str

    @property
    def grpc_name(self) -> str:
        """The full gRPC service name, e.g. "trisystem.v1.Brain"."""
        return str(self.descriptor.full_name)


def service_definition(name: str) -> ServiceDefinition:
    """The ``ServiceDefinition`` of service ``name`` ("brain", "cerebellum", "critic")."""
    if name not in SERVICES:
        raise ValueError(f"unknown service {name!r}; choose from {sorted(SERVICES)}")
    module_name, _, attr = SERVICES[name].partition(":")
    definition: ServiceDefinition = getattr(importlib.import_module(module_name), attr)
    return definition


class ModelClock:
    """Measures server-side model time: wrap exactly the backend call in ``with clock:``."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._start = 0.0

    def __enter__(self) -> ModelClock:
        self._start = time.perf_counter()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.seconds += time.perf_counter() - self._start


def card_to_proto(service: str, card: Card) -> common_pb2.ModelCard:
    """The ``ModelCard`` message for a backend's ``Card``."""
    return common_pb2.ModelCard(
        service=service, backend=card.backend, checkpoint_sha256=card.checkpoint_sha256, cameras=list(card.cameras),
        image_height=card.image_size, image_width=card.image_size, state_dim=card.state_dim,
        action_dim=card.action_dim, horizon=card.horizon, bins=card.bins, reads_privileged=card.reads_privileged,
        version=trisystem.__version__, task=card.task, control_hz=card.control_hz, extra=dict(card.extra))


class ModelServer:
    """One model server: a backend behind its service's gRPC servicer, with health, reflection and metrics.

    ``start`` binds and begins answering at once (health NOT_SERVING) and loads + warms the backend on the
    worker thread; health turns SERVING when that finishes. ``stop`` is graceful and quick.
    """

    def __init__(self, service: ServiceDefinition, backend: Backend, config: ServerConfig | None = None) -> None:
        if not isinstance(backend, service.backend_type):
            raise TypeError(f"{service.name} needs a {service.backend_type.__name__}, got {type(backend).__name__}")
        self.service = service
        self.backend = backend
        self.config = config or ServerConfig()
        self.metrics = ServerMetrics(service.name)
        self.port = 0
        self.metrics_port: int | None = None
        self.load_error: BaseException | None = None
        self.load_seconds: float | None = None
        self.servicer: Any = None  # made by start()
        self._card: Card | None = None
        self._vocab: Vocabulary | None = None
        self._ready = False
        self._worker = WorkerThread(f"{service.name}-model")
        self._health = health.aio.HealthServicer()
        self._server: grpc.aio.Server | None = None
        self._gate: TLSGate | None = None
        self._load_task: asyncio.Task[None] | None = None

    @property
    def backend_name(self) -> str:
        return self.backend.name or type(self.backend).__name__

    @property
    def ready(self) -> bool:
        """True once the backend is loaded and warmed up."""
        return self._ready

    @property
    def card(self) -> Card:
        """The backend's card (only once ready)."""
        if self._card is None:
            raise RuntimeError(f"{self.service.name} backend is not loaded yet")
        return self._card

    @property
    def vocab(self) -> Vocabulary:
        """The vocabulary of the card's task, for validating subtasks (only once ready)."""
        if self._vocab is None:
            raise RuntimeError(f"{self.service.name} backend is not loaded yet")
        return self._vocab

    @property
    def address(self) -> str:
        """``host:port`` to dial (IPv6 hosts bracketed)."""
        return host_port(self.config.host, self.port)

    def decode_observation(self, request: object) -> RobotObservation:
        """The request's observation, validated against the robot's cameras and the backend's card."""
        return decode_observation(request, self.card, self.config.robot_cameras)

    async def start(self) -> None:
        """Bind the gRPC port and the metrics endpoint, start serving, and begin loading the backend."""
        cfg = self.config
        server = grpc.aio.server(options=[
            ("grpc.max_receive_message_length", cfg.max_message_bytes),
            ("grpc.max_send_message_length", cfg.max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on a taken port must fail, not share it
        ])
        self.servicer = self.service.make_servicer(self)
        server.add_generic_rpc_handlers((self._handlers(),))
        health_pb2_grpc.add_HealthServicer_to_server(self._health, server)
        for name in (health.OVERALL_HEALTH, self.service.grpc_name):
            await self._health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        reflection.enable_server_reflection(
            (self.service.grpc_name, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
        try:
            self.port = self._listen(server)
            if cfg.metrics:
                wanted = cfg.metrics_port if cfg.metrics_port is not None else (
                    cfg.port + defaults.METRICS_OFFSET if cfg.port else 0)
                try:
                    self.metrics_port = self.metrics.start_http(cfg.host, wanted)
                except OSError as e:
                    raise OSError(f"{self.service.name}: cannot serve metrics on {cfg.host}:{wanted}: {e}") from e
        except OSError:
            if self._gate is not None:
                await self._gate.stop()
                self._gate = None
            raise
        self._server = server
        await server.start()
        if self._gate is not None:
            self._gate.start()
        self._load_task = asyncio.create_task(self._load(), name=f"{self.service.name}-load")

    def _listen(self, server: grpc.aio.Server) -> int:
        """Bind the gRPC port; with TLS, a private socket behind a ``TLSGate`` on the port. The port clients dial."""
        cfg = self.config
        address = host_port(cfg.host, cfg.port)
        try:
            if cfg.tls is None:
                port = server.add_insecure_port(address)
            else:
                self._gate = TLSGate(cfg.tls, self.service.name, self.metrics.tls_refused)
                server.add_insecure_port(self._gate.inner)
                port = self._gate.bind(cfg.host, cfg.port)
        except (RuntimeError, OSError) as e:
            raise OSError(f"{self.service.name}: cannot listen on {address}: {e}") from e
        if port == 0:
            raise OSError(f"{self.service.name}: cannot listen on {address}")
        return port
    def _handlers(self) -> grpc.GenericRpcHandler:
        """The servicer's RPCs; bytes that are not the request message get INVALID_ARGUMENT naming its type."""
        return generic_handler(self.service.descriptor, {
            m.name: self._guarded(m.name, getattr(self.servicer, m.name)) for m in self.service.descriptor.methods})

    def _guarded(self, method: str, behaviour: Callable[[Any, grpc.aio.ServicerContext], Awaitable[Any]]
                 ) -> Callable[[Any, grpc.aio.ServicerContext], Awaitable[Any]]:
        async def handle(request: Any, context: grpc.aio.ServicerContext) -> Any:
            if isinstance(request, Unparsable):
                return self._refuse(context, method, grpc.StatusCode.INVALID_ARGUMENT,
                                    f"the request is {request.reason}")
            return await behaviour(request, context)
        return handle

    async def _load(self) -> None:
        t0 = time.monotonic()
        try:
            await asyncio.get_running_loop().run_in_executor(self._worker, self._load_and_warm)
        except Exception as e:
            self.load_error = e
            log.error("%s backend %s failed to load: %s: %s", self.service.name, self.backend_name,
                      type(e).__name__, e)
            return
        self.load_seconds = time.monotonic() - t0
        self._ready = True
        self.metrics.describe(self.card.backend, self.card.checkpoint_sha256, self.card.reads_privileged)
        self.metrics.ready.set(1)
        for name in (health.OVERALL_HEALTH, self.service.grpc_name):
            await self._health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info("%s backend %s ready in %.2f s", self.service.name, self.backend_name, self.load_seconds)

    def _load_and_warm(self) -> None:  # on the worker thread
        self.backend.load()
        card = self.backend.card()
        vocab = vocabulary.load(card.task)
        self.backend.warmup()
        self._card, self._vocab = card, vocab

    async def wait_ready(self, timeout: float | None = None) -> None:
        """Wait until the backend is loaded and warmed up; ``RuntimeError`` if loading failed."""
        if self._load_task is None:
            raise RuntimeError("server not started")
        await asyncio.wait_for(asyncio.shield(self._load_task), timeout)
        if self.load_error is not None:
            raise RuntimeError(f"{self.service.name} backend {self.backend_name} failed to load: "
                               f"{self.load_error}") from self.load_error

    async def wait_loaded(self) -> None:
        """Wait until loading finished, successfully or not."""
        if self._load_task is not None:
            await asyncio.shield(self._load_task)

    async def stop(self, grace: float | None = None) -> None:
        """Report NOT_SERVING, let in-flight RPCs finish for ``grace`` seconds, then close everything."""
        await self._health.enter_graceful_shutdown()
        self.metrics.ready.set(0)
        if self._server is not None:
            await self._server.stop(self.config.grace_seconds if grace is None else grace)
            self._server = None
        if self._gate is not None:
            await self._gate.stop()
            self._gate = None
        if self._load_task is not None and not self._load_task.done():
            self._load_task.cancel()
        self._worker.shutdown(wait=False, cancel_futures=True)
        self.metrics.stop_http()

    async def unary(self, context: grpc.aio.ServicerContext, method: str, work: Callable[[ModelClock], R]) -> R | None:
        """Run ``work(clock)`` (decode, model call inside ``with clock:``, encode) on the worker thread and map
        its outcome to a status code, counting it and observing the model time. On failure the status is set on
        ``context`` and None returned, which the servicer returns as its answer."""
        if not self._ready:
            return self._refuse(context, method, grpc.StatusCode.UNAVAILABLE, self._not_ready())
        clock = ModelClock()
        remaining = context.time_remaining()
        deadline = None if remaining is None else time.monotonic() + remaining
        try:
            response = await asyncio.get_running_loop().run_in_executor(self._worker, _unless_expired, work, clock,
                                                                        deadline)
        except _Expired:
            return self._refuse(context, method, grpc.StatusCode.DEADLINE_EXCEEDED,
                                "deadline passed while queued behind another model call")
        except ValueError as e:
            return self._refuse(context, method, grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except BackendUnavailable as e:
            return self._refuse(context, method, grpc.StatusCode.UNAVAILABLE, str(e))
        except NoAnswer as e:
            return self._refuse(context, method, grpc.StatusCode.ABORTED, str(e))
        except asyncio.CancelledError:
            self.metrics.count(method, grpc.StatusCode.CANCELLED.name)
            raise
        except Exception as e:
            log.exception("%s.%s failed", self.service.name, method)
            return self._refuse(context, method, grpc.StatusCode.INTERNAL,
                                f"{self.service.name} backend {self.backend_name} failed: {type(e).__name__}: {e}")
        self.metrics.model_seconds.observe(clock.seconds)
        self.metrics.count(method, grpc.StatusCode.OK.name)
        return response

    async def describe(self, context: grpc.aio.ServicerContext) -> common_pb2.ModelCard | None:
        """The ``Describe`` answer: the backend's card, the server's version (None with UNAVAILABLE set on
        ``context`` before the backend is ready)."""
        if not self._ready:
            return self._refuse(context, "Describe", grpc.StatusCode.UNAVAILABLE, self._not_ready())
        self.metrics.count("Describe", grpc.StatusCode.OK.name)
        return card_to_proto(self.service.name, self.card)

    def _not_ready(self) -> str:
        return f"{self.service.name} backend {self.backend_name} is not ready (loading or warming up)"

    def _refuse(self, context: grpc.aio.ServicerContext, method: str, code: grpc.StatusCode, details: str) -> None:
        """Count the failure and set its status on ``context``; gRPC discards the (None) answer of a non-OK call.
        Not ``context.abort``: its exception's traceback forms a reference cycle with the handler's frames, which
        kept each refused request (megabytes of frames) alive until the next full garbage collection."""
        self.metrics.count(method, code.name)
        context.set_code(code)
        context.set_details(status_details(details))


def host_port(host: str, port: int) -> str:
    """``host:port`` as gRPC and URLs want it (an IPv6 host in brackets)."""
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


class _Expired(Exception):
    """The caller's deadline passed before the worker got to the request."""


def _unless_expired(work: Callable[[ModelClock], R], clock: ModelClock, deadline: float | None) -> R:
    # A request that waited out its deadline behind a slow call is skipped, so stale work never piles up.
    if deadline is not None and time.monotonic() >= deadline:
        raise _Expired
    return work(clock)


def make_backend(service: ServiceDefinition, name: str, options: dict[str, str] | None = None) -> Backend:
    """Instantiate backend ``name`` (a registry name or ``module:Class``) for ``service``, type-checked."""
    backend: Backend = load_backend(service.registry, name, options)
    if not isinstance(backend, service.backend_type):
        raise ValueError(f"backend {name!r} is a {type(backend).__name__}, not a {service.backend_type.__name__}")
    if not backend.name:
        backend.name = name
    return backend


async def serve(service: ServiceDefinition, backend: Backend, config: ServerConfig) -> int:
    """Serve until SIGTERM or SIGINT (then stop gracefully, well within 1 s); 1 if the backend fails to load."""
    server = ModelServer(service, backend, config)
    await server.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:
        log.info("%s: %s received, stopping", service.name, sig.name)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig)
    metrics = (f", metrics on http://{host_port(config.host, server.metrics_port)}/metrics"
               if server.metrics_port else "")
    log.info("%s (%s backend) listening on %s (%s)%s", service.name, server.backend_name, server.address,
             describe(config.tls), metrics)
    stopping = asyncio.create_task(stop.wait())
    loading = asyncio.create_task(server.wait_loaded())
    await asyncio.wait({stopping, loading}, return_when=asyncio.FIRST_COMPLETED)
    if server.load_error is not None:
        stopping.cancel()
        await server.stop(grace=0)
        return 1
    await stopping
    loading.cancel()
    await server.stop()
    log.info("%s stopped", service.name)
    return 0


def run(service_name: str, backend_name: str, options: dict[str, str] | None, config: ServerConfig) -> int:
    """Build the backend and serve it in this process until a signal (the ``trisystem serve`` command)."""
    service = service_definition(service_name)
    backend = make_backend(service, backend_name, options)
    return asyncio.run(serve(service, backend, config))


class ModelServicer:
    """What the three servicers share: the ``ModelServer`` they answer for, its backend, and ``Describe``. Put it
    before the generated servicer base so that its ``Describe`` wins."""

    def __init__(self, server: ModelServer) -> None:
        self._server = server
        self._backend: Any = server.backend

    async def Describe(self, request: common_pb2.DescribeRequest,
                       context: grpc.aio.ServicerContext) -> common_pb2.ModelCard:
        return await self._server.describe(context)
