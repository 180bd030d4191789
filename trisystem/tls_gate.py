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

Measured on this machine (2 cores, one 450 kB unary request per call): gRPC's own TLS p50 1.9 ms, through the gate
2.5-2.9 ms (plaintext 1.9-2.6 ms).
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
_CHUNK = 256 * 1024
_LIMIT = 4 * _CHUNK  # a StreamReader pauses its socket beyond twice this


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
            streams = await self._handshake(conn, address)
            if streams is not None:
                await self._forward(*streams, address)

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

    async def _handshake(self, conn: socket.socket,
                         address: str) -> tuple[asyncio.StreamReader, asyncio.StreamWriter, Peer] | None:
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=_LIMIT)
        protocol = asyncio.StreamReaderProtocol(reader)
        try:
            transport, _ = await loop.connect_accepted_socket(lambda: protocol, conn, ssl=self._context,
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
        writer = asyncio.StreamWriter(transport, protocol, reader, loop)
        return reader, writer, _peer(address, transport.get_extra_info("peercert"))

    async def _forward(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: Peer,
                       address: str) -> None:
        loop = asyncio.get_running_loop()
        self._connections += 1
        path = self._dir / f"peer-{self._connections}"
        inner = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            inner.bind(str(path))
            inner.setblocking(False)
            await loop.sock_connect(inner, str(self._socket))
            inner_reader, inner_writer = await asyncio.open_unix_connection(sock=inner, limit=_LIMIT)
        except OSError as e:
            log.error("TLS: %s link cannot reach its gRPC server for %s: %s", self.link, address, e)
            inner.close()
            writer.close()
            path.unlink(missing_ok=True)
            return
        key = f"unix:{path}"
        self._peers[key] = peer
        try:
            await asyncio.gather(_pump(reader, inner_writer), _pump(inner_reader, writer))
        finally:
            del self._peers[key]
            path.unlink(missing_ok=True)
            writer.close()
            inner_writer.close()


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Copy until either side ends; closing ``writer`` ends the pump of the other direction too."""
    try:
        while data := await reader.read(_CHUNK):
            writer.write(data)
            await writer.drain()
    except OSError:  # reset by the peer, or a TLS error after the handshake (ssl.SSLError is an OSError)
        pass
    finally:
        writer.close()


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
