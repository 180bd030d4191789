"""Start a model server in-process on a free loopback port, for tests and benchmarks.

    with serve_in_thread("critic", "oracle") as srv:
        channel = grpc.insecure_channel(srv.address)
        ...

The server runs on its own event loop in a daemon thread, so synchronous and asynchronous tests alike can
talk to it over real gRPC. ``wait_ready=False`` returns as soon as the port is bound (health NOT_SERVING).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from services.common.backend import Backend
from services.common.server import ModelServer, ServerConfig, host_port, make_backend, service_definition
from trisystem.tls import TLSConfig


@dataclass
class RunningServer:
    """A server started by ``serve_in_thread``."""

    server: ModelServer
    loop: asyncio.AbstractEventLoop

    @property
    def address(self) -> str:
        """``host:port`` to dial."""
        return self.server.address

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def metrics_port(self) -> int | None:
        return self.server.metrics_port

    @property
    def metrics_url(self) -> str:
        return f"http://{host_port(self.server.config.host, self.server.metrics_port or 0)}/metrics"

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Block until the backend is loaded and warmed up (``RuntimeError`` if loading failed)."""
        asyncio.run_coroutine_threadsafe(self.server.wait_ready(timeout), self.loop).result(timeout + 1.0)

    def stop(self, grace: float = 0.0) -> None:
        """Stop the server (idempotent)."""
        if self.loop.is_closed() or not self.loop.is_running():
            return
        asyncio.run_coroutine_threadsafe(self.server.stop(grace), self.loop).result(10.0)


@contextmanager
def serve_in_thread(service: str, backend: str | Backend, options: dict[str, str] | None = None, *,
                    wait_ready: bool = True, timeout: float = 60.0, host: str = "127.0.0.1",
                    metrics: bool = True, tls: TLSConfig | None = None) -> Iterator[RunningServer]:
    """Run ``service`` ("brain", "cerebellum", "critic") with ``backend`` (a registry name, ``module:Class``,
    or a ready instance) on a free port of ``host`` (over TLS with ``tls``); its metrics endpoint on another free
    port."""
    definition = service_definition(service)
    instance = backend if isinstance(backend, Backend) else make_backend(definition, backend, options)
    server = ModelServer(definition, instance, ServerConfig(host=host, port=0, metrics_port=0, metrics=metrics,
                                                            tls=tls))
    loop = asyncio.new_event_loop()
    started = threading.Event()
    stopped = asyncio.Event()
    failure: list[BaseException] = []

    async def main() -> None:
        try:
            await server.start()
        except BaseException as e:  # handed to the caller's thread below
            failure.append(e)
            return
        finally:
            started.set()
        await stopped.wait()

    thread = threading.Thread(target=loop.run_until_complete, args=(main(),), name=f"{service}-server",
                              daemon=True)
    thread.start()
    if not started.wait(timeout):
        raise TimeoutError(f"{service} server did not start within {timeout} s")
    if failure:
        thread.join(5.0)
        loop.close()
        raise failure[0]
    running = RunningServer(server, loop)
    try:
        if wait_ready:
            running.wait_ready(timeout)
        yield running
    finally:
        running.stop()
        loop.call_soon_threadsafe(stopped.set)
        thread.join(5.0)
        loop.close()
