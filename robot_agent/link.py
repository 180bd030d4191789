"""The agent's side of ``AgentLink.Connect``: dial out, keep one bidirectional stream, reconnect with backoff.

Upward the stream carries an ``AgentHello`` first, then reports (queued, never dropped while connected) and
observations from a latest-only mailbox: a new observation replaces one not yet sent, so the orchestrator never
receives a stale frame after a fresh one was captured. gRPC sends one message at a time, so the mailbox fills only
while the previous message is on the wire. Downward messages go to a callback on the link thread.

The orchestrator accepts a hello by sending the stream's headers with ``defaults.LINK_ACCEPTED_HEADER``, or
refuses it with a status that says why (a robot id already connected, a bad hello). A refused agent logs that
reason and redials with exponential backoff up to ``refused_backoff_max_s``; it never counts as connected, so it
never reports the link lost.
"""

from __future__ import annotations

import collections
import logging
import random
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc

from trisystem import defaults
from trisystem.tls import TLSConfig
from trisystem.v1 import agent_pb2, agent_pb2_grpc

log = logging.getLogger(__name__)

# Three raw 224² frames are ≈450 kB; leave room for larger cameras.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
# Ends of a stream before acceptance that are no refusal: the orchestrator was unreachable, or we hung up.
_NOT_REFUSALS = frozenset({grpc.StatusCode.OK, grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED,
                           grpc.StatusCode.DEADLINE_EXCEEDED})


@dataclass(frozen=True)
class LinkConfig:
    """Where to dial and how to retry."""

    target: str = defaults.address(defaults.LINK_PORT)
    backoff_initial_s: float = 0.2
    backoff_max_s: float = 5.0
    refused_backoff_max_s: float = 30.0  # a refusal (e.g. a robot id already connected) rarely clears at once
    connect_timeout_s: float = 2.0
    keepalive_s: float = 20.0  # HTTP/2 pings detect a silently dead peer between hosts
    max_reports: int = 256  # queued reports beyond this drop the oldest (only while the stream is slow)
    tls: TLSConfig | None = None  # None: plaintext (loopback only); else TLS, with the robot's certificate if given


@dataclass(frozen=True)
class Refusal:
    """Why the orchestrator refused this agent's hello: the gRPC status it answered."""

    code: grpc.StatusCode
    detail: str

    def __str__(self) -> str:
        return f"{self.code.name}: {self.detail}"


class AgentLinkClient:
    """A reconnecting client of ``AgentLink.Connect`` running on its own thread."""

    def __init__(self, config: LinkConfig, hello: agent_pb2.AgentHello,
                 on_message: Callable[[agent_pb2.AgentDown], None],
                 on_connection: Callable[[bool], None] | None = None) -> None:
        self.config = config
        self._hello = hello
        self._on_message = on_message
        self._on_connection = on_connection or (lambda up: None)
        self._cond = threading.Condition()
        self._reports: collections.deque[agent_pb2.AgentReport] = collections.deque(maxlen=config.max_reports)
        self._observation: agent_pb2.AgentUp | None = None  # an AgentUp holding one observation
        self._stream_id = 0  # bumps per connection so an old request generator ends
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread: threading.Thread | None = None
        self._call: grpc.Future | None = None
        self.connections = 0  # streams the orchestrator accepted, for tests and logs
        self.refusals = 0  # hellos the orchestrator refused
        self.refusal: Refusal | None = None  # the latest refusal, None once a stream is accepted
        self.observations_sent = 0
        self.observations_replaced = 0

    @property
    def connected(self) -> bool:
        """Whether a stream to the orchestrator is open now."""
        return self._connected.is_set()

    def wait_connected(self, timeout: float | None = None) -> bool:
        """Block until a stream is open (or ``timeout``); returns whether it is."""
        return self._connected.wait(timeout)

    def start(self) -> None:
        """Start dialing on a background thread."""
        if self._thread is not None:
            raise RuntimeError("link already started")
        self._thread = threading.Thread(target=self._run, name="agent-link", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Close the stream and stop reconnecting."""
        self._stop.set()
        with self._cond:
            self._stream_id += 1
            self._cond.notify_all()
        call = self._call
        if call is not None:
            call.cancel()
        if self._thread is not None:
            self._thread.join(timeout)

    def offer_observation(self, message: agent_pb2.AgentUp) -> None:
        """Put an ``AgentUp`` carrying an observation in the latest-only mailbox (replacing one not yet sent).

        Taking the finished ``AgentUp`` lets the caller encode the frames in place (``codec.observation_to_proto(...,
        out=message.observation)``): wrapping an ``Observation`` afterwards would copy all its frames again.
        """
        if message.WhichOneof("msg") != "observation":
            raise ValueError("offer_observation needs an AgentUp whose msg is an observation")
        with self._cond:
            if self._observation is not None:
                self.observations_replaced += 1
            self._observation = message
            self._cond.notify_all()

    def mailbox_empty(self) -> bool:
        """Whether the last offered observation has been handed to gRPC."""
        with self._cond:
            return self._observation is None

    def wait_mailbox_empty(self, timeout: float) -> bool:
        """Block until the mailbox is empty (or ``timeout``); returns whether it is."""
        with self._cond:
            return self._cond.wait_for(lambda: self._observation is None, timeout)

    def send_report(self, report: agent_pb2.AgentReport) -> None:
        """Queue a report; it is sent before any pending observation. Dropped if no stream is open."""
        if not self.connected:
            return
        with self._cond:
            self._reports.append(report)
            self._cond.notify_all()

    def _requests(self, stream_id: int) -> Iterator[agent_pb2.AgentUp]:
        yield agent_pb2.AgentUp(hello=self._hello)
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._stream_id != stream_id or bool(self._reports)
                                    or self._observation is not None)
                if self._stream_id != stream_id:
                    return
                if self._reports:
                    msg = agent_pb2.AgentUp(report=self._reports.popleft())
                else:
                    msg = self._observation
                    self._observation = None
                    self.observations_sent += 1
                self._cond.notify_all()
            yield msg

    def _channel(self) -> grpc.Channel:
        ka = int(self.config.keepalive_s * 1000)
        options = [
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.keepalive_time_ms", ka),
            ("grpc.keepalive_timeout_ms", max(1000, ka // 2)),
            # Reconnect timing is ours (backoff below); keep the channel from adding its own long waits.
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 1000),
        ]
        if self.config.tls is None:
            return grpc.insecure_channel(self.config.target, options=options)
        return grpc.secure_channel(self.config.target, self.config.tls.channel_credentials(), options=options)

    def _run(self) -> None:
        backoff = self.config.backoff_initial_s
        while not self._stop.is_set():
            refusals = self.refusals
            if self._serve_one_stream():
                backoff = self.config.backoff_initial_s
            if self._stop.is_set():
                break
            refused = self.refusals > refusals
            delay = backoff * (0.75 + 0.5 * random.random())  # jitter so many robots do not redial in lockstep
            if refused:
                log.warning("the orchestrator at %s refused this agent: %s; redialing in %.1f s", self.config.target,
                            self.refusal, delay)
            else:
                log.info("agent link down; redialing %s in %.2f s", self.config.target, delay)
            self._stop.wait(delay)
            cap = self.config.refused_backoff_max_s if refused else self.config.backoff_max_s
            backoff = min(cap, backoff * 2)

    def _serve_one_stream(self) -> bool:
        """Run one stream until it ends; True if the orchestrator accepted it (``refusal`` says why not)."""
        with self._channel() as channel:
            try:
                grpc.channel_ready_future(channel).result(timeout=self.config.connect_timeout_s)
            except grpc.FutureTimeoutError:
                return False
            with self._cond:
                self._stream_id += 1
                stream_id = self._stream_id
                self._reports.clear()  # reports of a previous stream mean nothing to a new session
                self._observation = None
            stub = agent_pb2_grpc.AgentLinkStub(channel)
            self._call = call = stub.Connect(self._requests(stream_id))
            accepted = False
            try:
                accepted = defaults.LINK_ACCEPTED_HEADER in tuple(call.initial_metadata() or ())
                if not accepted:  # the status of a refusal comes without headers
                    if call.code() not in _NOT_REFUSALS:
                        self.refusals += 1
                        self.refusal = Refusal(call.code(), call.details() or "")
                    return False
                self.refusal = None
                self.connections += 1
                self._connected.set()
                self._on_connection(True)
                for down in call:
                    self._on_message(down)
                log.info("orchestrator closed the agent link")
            except grpc.RpcError as e:
                if not self._stop.is_set():
                    log.warning("agent link error: %s %s", e.code(), e.details())
            finally:
                self._connected.clear()
                with self._cond:
                    self._stream_id += 1  # ends this stream's request generator
                    self._cond.notify_all()
                self._call = None
                if accepted:
                    self._on_connection(False)
        return accepted
