"""The TLS front of a secured gRPC server: it terminates TLS, and logs and counts every peer it refuses.

gRPC's Python servers terminate TLS inside gRPC's C core, where a failed handshake (a plaintext client, a client
without a certificate, a certificate of another CA) never reaches Python: nothing could log or count it, nor tell
which peer it was. So a secured server binds gRPC to a unix socket in a private directory (mode 0700: only its own
user, who can read its key anyway, gets there) and puts this gate on its public port. Per connection, the gate peeks
at the first byte (a TLS handshake record starts with 0x16), runs the handshake with the standard ``ssl`` module
(``TLSConfig.server_context``), and only then connects to the gRPC socket from a path of its own, so that the
server's ``context.peer()`` names that connection and ``peer()`` says who is behind it. Each refusal logs one
warning naming the link, the peer's address and why, and calls ``on_refused(reason)``, which each process points
at its ``trisystem_tls_refused_total{link,reason}`` counter.

Its cost, measured on this 2-core machine while other jobs ran (p50 of 300 unary calls on loopback, client and
server in one process): a 450 kB request 3.0-3.2 ms through the gate, 2.0-2.3 ms over gRPC's own TLS, 1.3-1.6 ms
plaintext; a 40 kB one 1.3-1.4, 1.0-1.1 and 0.8-1.0 ms.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import shutil
import socket
import ssl
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trisystem.tls import Peer, TLSConfig

log = logging.getLogger("trisystem.tls")

TLS_HANDSHAKE_RECORD = b"\x16"


def log_refusal(link: str, address: str, reason: str, detail: str) -> None:
    """The one log line of a refused peer, the same for the gate and the checks behind it."""
    log.warning("TLS: %s link refused %s (%s): %s", link, address, reason, detail)


class TLSGate:
    """TLS on ``host:port`` in front of a gRPC server listening on ``inner``: ``add_insecure_port(gate.inner)``,
    ``bind``, start the gRPC server, then ``start`` the gate."""

    def __init__(self, config: TLSConfig, link: str, on_refused: Callable[[str], None] | None = None,
                 handshake_timeout_s: float = 10.0) -> None:
        self.link = link
        self.handshake_timeout_s = handshake_timeout_s
        self._context = config.server_context()
        self._on_refused = on_refused or (lambda reason: None)
        self._dir = Path(tempfile.mkdtemp(prefix="trisystem-tls-"))
        self._socket = self._dir / "grpc.sock"
        self.inner = f"unix:{self._socket}"
        self._listener: socket.socket | None = None
        self._accepting: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._peers: dict[str, Peer] = {}
        self._connections = 0

    def bind(self, host: str, port: int) -> int:
        """Listen on ``host:port`` (0 picks a port); the bound port. ``OSError`` if it is taken."""
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        listener = socket.create_server((host.strip("[]"), port), family=family)
        listener.setblocking(False)
        self._listener = listener
        return int(listener.getsockname()[1])

    def start(self) -> None:
        """Begin accepting connections (from the running event loop), once the gRPC server listens on ``inner``."""
        if self._listener is None:
            raise RuntimeError("bind() the gate before starting it")
        self._accepting = asyncio.create_task(self._accept(), name=f"tls-gate-{self.link}")

    def peer(self, grpc_peer: str) -> Peer | None:
        """Who is behind the gRPC connection ``context.peer()`` names; None if it did not come through the gate."""
        return self._peers.get(grpc_peer)

    async def stop(self) -> None:
        """Stop listening, close every connection and remove the private directory."""
        if self._accepting is not None:
            self._accepting.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._accepting
        if self._listener is not None:
            self._listener.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        shutil.rmtree(self._dir, ignore_errors=True)

    async def _accept(self) -> None:
        assert self._listener is not None
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, addr = await loop.sock_accept(self._listener)
            except OSError as e:  # e.g. out of file descriptors: keep serving the connections that exist
                log.error("TLS: %s link cannot accept: %s", self.link, e)
                await asyncio.sleep(0.5)
                continue
            task = asyncio.create_task(self._serve(conn, _address(addr)))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    def _refuse(self, address: str, reason: str, detail: str) -> None:
        log_refusal(self.link, address, reason, detail)
        self._on_refused(reason)

    async def _serve(self, conn: socket.socket, address: str) -> None:
        with contextlib.closing(conn):
            try:
                first = await self._first_byte(conn)
            except (OSError, TimeoutError):
                return
            if not first:  # closed before saying anything: a port probe, not a peer to refuse
                return
            if first != TLS_HANDSHAKE_RECORD:
                self._refuse(address, "plaintext", "the peer did not start TLS (a client without TLS settings?); "
                             "this link requires TLS")
                return
            handshake = await self._handshake(conn, address)
            if handshake is not None:
                await self._forward(*handshake, address)

    async def _first_byte(self, conn: socket.socket) -> bytes:
        loop = asyncio.get_running_loop()
        readable: asyncio.Future[None] = loop.create_future()

        def ready() -> None:
            if not readable.done():
                readable.set_result(None)

        loop.add_reader(conn.fileno(), ready)
        try:
            await asyncio.wait_for(readable, self.handshake_timeout_s)
        finally:
            loop.remove_reader(conn.fileno())
        return conn.recv(1, socket.MSG_PEEK)

    async def _handshake(self, conn: socket.socket, address: str) -> tuple[_Pipe, Peer] | None:
        loop = asyncio.get_running_loop()
        outer = _Pipe()
        try:
            transport, _ = await loop.connect_accepted_socket(lambda: outer, conn, ssl=self._context,
                                                              ssl_handshake_timeout=self.handshake_timeout_s)
        except ssl.SSLCertVerificationError as e:
            self._refuse(address, "untrusted_certificate",
                         f"its certificate is not one the configured CA signed ({e.verify_message})")
            return None
        except ssl.SSLError as e:
            if e.reason == "PEER_DID_NOT_RETURN_A_CERTIFICATE":
                self._refuse(address, "no_certificate", "no client certificate; this link requires mutual TLS with "
                             "a certificate the configured CA signed")
            else:
                self._refuse(address, "handshake_failed", f"TLS handshake failed: {e.reason or e}")
            return None
        except (OSError, TimeoutError) as e:
            self._refuse(address, "handshake_failed", f"TLS handshake failed: {e or type(e).__name__}")
            return None
        return outer, _peer(address, transport.get_extra_info("peercert"))

    async def _forward(self, outer: _Pipe, peer: Peer, address: str) -> None:
        loop = asyncio.get_running_loop()
        self._connections += 1
        path = self._dir / f"peer-{self._connections}"
        inner_socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            inner_socket.bind(str(path))
            inner_socket.setblocking(False)
            await loop.sock_connect(inner_socket, str(self._socket))
            _, inner = await loop.create_unix_connection(_Pipe, sock=inner_socket)
        except OSError as e:
            log.error("TLS: %s link cannot reach its gRPC server for %s: %s", self.link, address, e)
            inner_socket.close()
            outer.close()
            path.unlink(missing_ok=True)
            return
        key = f"unix:{path}"
        self._peers[key] = peer
        try:
            await _Pipe.join(outer, inner)
        finally:
            del self._peers[key]
            path.unlink(missing_ok=True)
            outer.close()
            inner.close()


class _Pipe(asyncio.Protocol):
    """One side of a forwarded connection: what it receives is written to the other side, it stops reading while
    the other side cannot write, and either side's end closes both."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.other: _Pipe | None = None
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    @staticmethod
    async def join(a: _Pipe, b: _Pipe) -> None:
        """Forward between ``a`` and ``b`` until either closes."""
        a.other, b.other = b, a
        for side in (a, b):
            if side.transport is not None:
                side.transport.resume_reading()
        await asyncio.wait([a.closed, b.closed], return_when=asyncio.FIRST_COMPLETED)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        transport.pause_reading()  # until join(): nothing may arrive before the other side exists

    def data_received(self, data: bytes) -> None:
        if self.other is not None and self.other.transport is not None:
            self.other.transport.write(data)

    def eof_received(self) -> bool:
        return False  # close the transport: HTTP/2 never half-closes

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)
        if self.other is not None:
            self.other.close()

    def pause_writing(self) -> None:
        if self.other is not None and self.other.transport is not None:
            self.other.transport.pause_reading()

    def resume_writing(self) -> None:
        if self.other is not None and self.other.transport is not None:
            self.other.transport.resume_reading()

    def close(self) -> None:
        """Close this side (idempotent)."""
        if self.transport is not None:
            self.transport.close()


def _address(addr: Any) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _peer(address: str, cert: dict[str, Any] | None) -> Peer:
    """The names of a verified certificate (``ssl``'s ``getpeercert()`` form); none without mutual TLS."""
    if not cert:
        return Peer(address)
    uris = tuple(value for kind, value in cert.get("subjectAltName", ()) if kind == "URI")
    names = [value for rdn in cert.get("subject", ()) for key, value in rdn if key == "commonName"]
    return Peer(address, uris=uris, common_name=names[0] if names else "")
