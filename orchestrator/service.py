"""The orchestrator service: the AgentLink gRPC server, the connected robots, and their tasks.

``Orchestrator`` is the control API documented in ``orchestrator.tasks`` (the REST panel is built on it). It lives in
one asyncio loop: ``await orch.start(host, port)`` serves ``AgentLink`` (agents dial in, one stream per robot, the
first message a hello), ``await orch.shutdown()`` stops every task and the server. The task table persists in
``<home>/runs/tasks.sqlite3`` (``orchestrator.store``), so a restarted orchestrator still lists earlier tasks.
"""

from __future__ import annotations

import asyncio
import dataclasses
import importlib
import importlib.util
import logging
import os
import secrets
import sqlite3
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import grpc.aio

from orchestrator import admission, metrics, store
from orchestrator.clients import MAX_MESSAGE_BYTES, Deadlines, Endpoints, ModelClients
from orchestrator.events import EventHub
from orchestrator.link import RobotLink
from orchestrator.lockstep import LockstepSession
from orchestrator.recorder import FrameSink, RunRecorder
from orchestrator.scheduler import Scheduler, SchedulerConfig
from orchestrator.session import HEAD_CAMERA, Session
from orchestrator.session_config import SessionConfig
from orchestrator.store import TaskStore
from orchestrator.tasks import RobotBusy, RobotInfo, TaskRequest, TaskStatus, UnknownRobot, UnknownTask
from orchestrator.uplink import Uplink, UplinkError, hello_of
from trisystem import codec, defaults, vocabulary
from trisystem.memory import release_free_memory
from trisystem.tls import ROBOT_URI_PREFIX, TLSConfig
from trisystem.tls_gate import TLSGate, log_refusal
from trisystem.v1 import agent_pb2, agent_pb2_grpc
from trisystem.wire import Unparsable, generic_handler

JPEG_QUALITY = 85
log = logging.getLogger(__name__)
LINK = "agent"  # the agent link's name in logs and in trisystem_tls_refused_total{link}


def trisystem_home() -> Path:
    """Where ``runs/`` goes: ``$TRISYSTEM_HOME``, else the working directory (``docs/architecture.md``,
    "Processes and ports")."""
    return Path(os.environ.get("TRISYSTEM_HOME") or Path.cwd())


@dataclass(frozen=True)
class OrchestratorConfig:
    """Everything the orchestrator process is configured with."""

    endpoints: Endpoints = field(default_factory=Endpoints)
    deadlines: Deadlines = field(default_factory=Deadlines)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    session: SessionConfig = field(default_factory=SessionConfig)
    home: Path | None = None  # None: trisystem_home() when a task starts
    task: str = "arrange_tableware"  # the vocabulary of memory strings and subtasks
    tasks_kept: int = 500  # finished tasks kept for the API, in memory and in the store (their run dirs stay on disk)
    reports: bool = True  # head-camera video and timeline PNG per run (orchestrator.report), where available
    link_silence_s: float = 5.0  # a robot's stream silent this long may be taken over by a new one (admission)
    # None: plaintext (loopback only). Else TLS on the agent link (a TLSGate) and towards the model servers, with
    # this process's certificate; with ``mutual``, a robot's certificate must name the robot id it announces.
    tls: TLSConfig | None = None

    def __post_init__(self) -> None:
        if not self.link_silence_s > 0:
            raise ValueError(f"link_silence_s must be > 0, got {self.link_silence_s}")


class Orchestrator:
    """Connected robots and their tasks; see ``orchestrator.tasks`` for the API contract."""

    def __init__(self, config: OrchestratorConfig | None = None) -> None:
        self.config = config or OrchestratorConfig()
        self.vocab = vocabulary.load(self.config.task)
        self.hub = EventHub()
        self._links: dict[str, RobotLink] = {}
        self._sessions: dict[str, Session] = {}  # running tasks
        # Finished tasks, newest first: only their status. A finished session would keep its link, and with it
        # the link's last observation (three raw frames), for as long as the task is listed. Those of the
        # orchestrator's earlier runs come from the store.
        self._past: dict[str, TaskStatus] = {}
        self._store: TaskStore | None = None
        self._runners: dict[str, asyncio.Task[TaskStatus]] = {}
        self._busy: dict[str, str] = {}  # robot -> running task id
        self._epochs: dict[str, int] = {}  # robot -> highest epoch of its past connections
        self._jpeg_cache: dict[str, tuple[int, bytes]] = {}
        self._clients: ModelClients | None = None
        self._server: grpc.aio.Server | None = None
        self._gate: TLSGate | None = None
        self.link_port: int | None = None

    # ----------------------------------------------------------------------------------------------- process
    async def start(self, host: str = "127.0.0.1", port: int = defaults.LINK_PORT) -> int:
        """Read the task store, open the model-server channels and serve AgentLink on ``host:port`` (0 picks a
        port); the bound port."""
        self._store = TaskStore(self._home() / "runs" / store.STORE_NAME)
        self._past = {status.id: status for status in self._store.recover(self.config.tasks_kept)}
        self.hub.listen(self._persist)
        tls = self.config.tls
        self._clients = ModelClients(self.config.endpoints, self.config.deadlines, tls)
        self._server = grpc.aio.server(options=[("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                                                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)])
        service = AgentLinkService(self)
        self._server.add_generic_rpc_handlers((generic_handler(agent_pb2.DESCRIPTOR.services_by_name["AgentLink"],
                                                               {"Connect": service.Connect}),))
        if tls is None:
            bound = self._server.add_insecure_port(f"{host}:{port}")
            if bound == 0:
                raise OSError(f"cannot listen on {host}:{port}")
            await self._server.start()
        else:
            self._gate = TLSGate(tls, LINK, _count_refusal)
            self._server.add_insecure_port(self._gate.inner)
            try:
                bound = self._gate.bind(host, port)
            except OSError as e:
                await self._gate.stop()
                raise OSError(f"cannot listen on {host}:{port}: {e}") from e
            await self._server.start()
            self._gate.start()
        self.link_port = bound
        return bound

    async def shutdown(self, grace: float = 1.0) -> None:
        """Stop every running task (the robots hold), close the agent streams, the server and the channels."""
        for session in list(self._sessions.values()):
            session.stop("orchestrator shut down")
        runners = [r for r in self._runners.values() if not r.done()]
        if runners:
            await asyncio.wait(runners, timeout=grace)
        for link in list(self._links.values()):
            link.close()
        if self._server is not None:
            await self._server.stop(grace)
        if self._gate is not None:
            await self._gate.stop()
        if self._clients is not None:
            await self._clients.close()
        self.hub.close()
        if self._store is not None:
            self._store.close()
            self._store = None

    # ----------------------------------------------------------------------------------------------- control API
    async def start_task(self, request: TaskRequest) -> str:
        """Start an episode; the task id. ``UnknownRobot``, ``RobotBusy``, ``ValueError`` for a bad request."""
        if self._clients is None:
            raise RuntimeError("the orchestrator is not started")
        link = self._links.get(request.robot)
        if link is None:
            raise UnknownRobot(f"robot {request.robot!r} is not connected; connected: {sorted(self._links)}")
        if request.robot in self._busy:
            raise RobotBusy(f"robot {request.robot!r} is running task {self._busy[request.robot]}")
        scheduler = Scheduler(self.vocab, request.mode, self.config.scheduler, instruction=request.instruction)
        session_config = self.config.session
        if request.time_limit_s is not None:
            session_config = dataclasses.replace(session_config, time_limit_s=request.time_limit_s)
        task_id = _task_id(request.robot)
        run_dir = self._home() / "runs" / task_id
        status = TaskStatus(id=task_id, robot=request.robot, instruction=request.instruction, mode=request.mode,
                            scenario=request.scenario, seed=int(request.seed), run_dir=str(run_dir))
        kind = LockstepSession if link.hello.lockstep else Session  # the simulated clock is the agent's
        session = kind(status, link, self._clients, scheduler, self._recorder(run_dir), session_config, hub=self.hub)
        self._sessions[task_id] = session
        self._busy[request.robot] = task_id
        self._runners[task_id] = asyncio.create_task(self._run(session), name=f"task {task_id}")
        self._save(status)
        self._forget_old_tasks()
        return task_id

    async def stop_task(self, task_id: str) -> TaskStatus:
        """Stop a task and wait until it has ended; a finished task is returned as it is."""
        if task_id in self._past:
            return _snapshot(self._past[task_id])
        session = self._session(task_id)
        session.stop()
        runner = self._runners.get(task_id)
        if runner is not None and not runner.done():
            await asyncio.wait([runner])
        return _snapshot(session.status)

    def tasks(self) -> list[TaskStatus]:
        """Every task kept, newest first (those of earlier runs after this run's)."""
        return ([_snapshot(s.status) for s in reversed(self._sessions.values())]
                + [_snapshot(status) for status in self._past.values()])

    def task(self, task_id: str) -> TaskStatus:
        """One task; ``UnknownTask``."""
        if task_id in self._past:
            return _snapshot(self._past[task_id])
        return _snapshot(self._session(task_id).status)

    def robots(self) -> list[RobotInfo]:
        """The connected agents."""
        return [RobotInfo(id=link.id, kind=link.hello.robot_kind, cameras=tuple(link.hello.cameras),
                          state_dim=link.hello.state_dim, action_dim=link.hello.action_dim,
                          control_hz=link.hello.control_hz, connected_at=link.connected_at,
                          task=self._busy.get(link.id), peer=link.peer)
                for link in self._links.values()]

    def latest_frame(self, robot: str) -> bytes | None:
        """The latest head-camera frame of ``robot`` as JPEG; None before its first frame; ``UnknownRobot``."""
        link = self._links.get(robot)
        if link is None:
            raise UnknownRobot(f"robot {robot!r} is not connected")
        obs = link.latest
        if obs is None:
            return None
        cached = self._jpeg_cache.get(robot)
        if cached is not None and cached[0] == obs.seq:
            return cached[1]
        image = next((img for img in obs.images if img.camera == HEAD_CAMERA), None)
        if image is None:
            return None
        if image.WhichOneof("payload") == "jpeg":
            jpeg = bytes(image.jpeg)
        else:
            try:
                jpeg = codec.image_to_proto(HEAD_CAMERA, codec.image_from_proto(image), jpeg_quality=JPEG_QUALITY).jpeg
            except codec.CodecError:
                return None
        self._jpeg_cache[robot] = (int(obs.seq), jpeg)
        return jpeg

    def subscribe(self, task_id: str | None = None, after: int | None = None) -> AsyncIterator[dict[str, Any]]:
        """Events of every task, or of ``task_id``, as they happen (see ``orchestrator.tasks``). With ``after``, the
        kept events of ``task_id`` numbered above it come first (``UnknownTask``)."""
        if after is None:
            return self.hub.subscribe(task_id)
        if task_id is None:
            raise ValueError("after needs a task_id: event numbers count within one task")
        status = self._past[task_id] if task_id in self._past else self._session(task_id).status
        return self.hub.subscribe(task_id, backlog=lambda: [e for e in status.events if e["seq"] > after])

    def health(self) -> dict[str, Any]:
        """For ``/api/health``."""
        return {"status": "ok", "link_port": self.link_port, "robots": sorted(self._links),
                "running": dict(self._busy), "tasks": len(self._sessions) + len(self._past)}

    # ----------------------------------------------------------------------------------------------- internals
    async def _run(self, session: Session) -> TaskStatus:
        task_id = session.status.id
        try:
            return await session.run()
        finally:
            if self._busy.get(session.robot) == task_id:
                del self._busy[session.robot]
            self._past = {task_id: session.status, **self._past}
            del self._sessions[task_id]
            self._save(session.status)
            release_free_memory()  # the episode's frames (trisystem.memory)
            self._runners.pop(task_id, None)

    def _home(self) -> Path:
        return self.config.home or trisystem_home()

    def _persist(self, event: dict[str, Any]) -> None:
        """An event was published: write its task's row again if the event changed what the status shows."""
        if event.get("type") in store.PERSISTED_EVENTS and (session := self._sessions.get(event.get("task", ""))):
            self._save(session.status)

    def _save(self, status: TaskStatus) -> None:
        if self._store is None:  # shut down while a task still ends
            return
        try:
            self._store.save(status)
        except (sqlite3.Error, TypeError, ValueError) as e:  # the task runs on; only its row after a crash is older
            log.error("cannot save task %s to %s: %s", status.id, self._store.path, e)

    def _recorder(self, run_dir: Path) -> RunRecorder:
        """Trace and summary always; the head video and timeline through ``orchestrator.report`` if enabled."""
        if not self.config.reports or importlib.util.find_spec("orchestrator.report") is None:
            return RunRecorder(run_dir)
        report = importlib.import_module("orchestrator.report")
        sink: FrameSink = report.HeadVideoWriter(run_dir / report.VIDEO_NAME)
        return RunRecorder(run_dir, sink, finalize=report.make_report)

    def _session(self, task_id: str) -> Session:
        session = self._sessions.get(task_id)
        if session is None:
            raise UnknownTask(f"no task {task_id!r}")
        return session

    def _forget_old_tasks(self) -> None:
        for tid in list(self._past)[max(0, self.config.tasks_kept - len(self._sessions)):]:
            del self._past[tid]

    def admit(self, robot_id: str, grpc_peer: str) -> tuple[str, admission.Refusal | None]:
        """The address of the agent behind ``grpc_peer``, and why it may not connect as ``robot_id`` (None: it may).

        Under mutual TLS its certificate must name that robot; such a refusal is logged and counted as a TLS one."""
        tls = self.config.tls
        if self._gate is None or tls is None:
            return grpc_peer, None
        peer = self._gate.peer(grpc_peer)
        if peer is None:  # the private gRPC socket reached without the gate: only this process's user can
            return grpc_peer, _tls_refusal(grpc_peer, "no_tls", "the connection did not come through the TLS gate")
        if not tls.mutual:
            return peer.address, None
        if peer.robot_id is None:
            return peer.address, _tls_refusal(
                peer.address, "no_robot_identity", f"its certificate names no robot (robot certificates carry "
                f"{ROBOT_URI_PREFIX}<id>: `trisystem certs issue robot {robot_id}`)")
        if peer.robot_id != robot_id:
            return peer.address, _tls_refusal(
                peer.address, "robot_id_mismatch",
                f"it announced robot {robot_id!r} but its certificate is robot {peer.robot_id!r}")
        return peer.address, None

    def register(self, link: RobotLink) -> admission.Refusal | None:
        """An agent said hello: register it, or return why it is refused (its robot id is held by a live stream).
        A stream that fell silent is replaced."""
        refusal = admission.duplicate_refusal(link.id, self._links, self.config.link_silence_s)
        if refusal is not None:
            return refusal
        old = self._links.get(link.id)
        if old is not None:
            log.warning("robot %s: its stream from %s was silent for %.1f s; the new one from %s replaces it", link.id,
                        old.peer, old.silent_for(), link.peer)
            old.close()
            self._epochs[link.id] = max(self._epochs.get(link.id, 0), old.epoch)
        link.epoch = max(link.epoch, self._epochs.get(link.id, 0))
        self._links[link.id] = link
        self.hub.publish({"type": "robot", "robot": link.id, "connected": True, "t": 0.0})
        return None

    def unregister(self, link: RobotLink) -> None:
        """An agent's stream ended."""
        self._epochs[link.id] = max(self._epochs.get(link.id, 0), link.epoch)
        if self._links.get(link.id) is link:
            del self._links[link.id]
            self._jpeg_cache.pop(link.id, None)
            self.hub.publish({"type": "robot", "robot": link.id, "connected": False, "t": 0.0})


class AgentLinkService(agent_pb2_grpc.AgentLinkServicer):
    """``AgentLink.Connect``: hello first, then observations and reports up; chunks, flush, reset, stop down."""

    def __init__(self, orchestrator: Orchestrator) -> None:
        self.orch = orchestrator

    async def Connect(self, request_iterator: AsyncIterator[agent_pb2.AgentUp | Unparsable],  # noqa: N802
                      context: grpc.aio.ServicerContext) -> AsyncIterator[agent_pb2.AgentDown]:
        try:
            first = await anext(aiter(request_iterator))
        except StopAsyncIteration:
            return
        peer = context.peer()
        try:
            hello = hello_of(first)
        except UplinkError as e:
            admission.refuse(context, admission.malformed(e), _announced(first), peer)
            return
        peer, refusal = self.orch.admit(hello.robot_id, peer)
        if refusal is None:
            link = RobotLink(hello, peer=peer)
            refusal = self.orch.register(link)
        if refusal is not None:
            admission.refuse(context, refusal, hello.robot_id, peer)
            return
        await context.send_initial_metadata((defaults.LINK_ACCEPTED_HEADER,))
        reader = asyncio.create_task(self._read(request_iterator, link, Uplink(hello)))
        try:
            async for message in link.outgoing():
                yield message
        finally:
            reader.cancel()
            link.close()
            self.orch.unregister(link)
        if link.error is not None:
            admission.refuse(context, admission.malformed(link.error), link.id, link.peer)

    async def _read(self, request_iterator: AsyncIterator[agent_pb2.AgentUp | Unparsable], link: RobotLink,
                    uplink: Uplink) -> None:
        try:
            async for up in request_iterator:
                up = uplink.check(up)
                kind = up.WhichOneof("msg")
                if kind == "observation":
                    metrics.ACTIONS_BUFFERED.labels(robot=link.id).set(up.observation.actions_buffered)
                    link.deliver_observation(up.observation)
                elif kind == "report":
                    if up.report.kind == agent_pb2.AgentReport.CONTROL_STATS:
                        _control_stats(link.id, up.report.control)
                    link.deliver_report(up.report)
        except UplinkError as e:
            link.close(e.with_traceback(None))  # kept on the link: its traceback would hold this frame and the message
        except (grpc.aio.AioRpcError, asyncio.CancelledError):
            pass
        except Exception:  # an orchestrator bug must not end the robot's link without a word
            log.exception("robot %s: handling its message failed; closing its link", link.id)
            raise
        finally:
            link.close()


def _count_refusal(reason: str) -> None:
    metrics.TLS_REFUSED.labels(link=LINK, reason=reason).inc()


def _tls_refusal(address: str, reason: str, detail: str) -> admission.Refusal:
    """A peer whose certificate does not admit it, in the TLS gate's log line and metric."""
    log_refusal(LINK, address, reason, detail)
    _count_refusal(reason)
    return admission.Refusal(grpc.StatusCode.PERMISSION_DENIED, reason, f"refused: {detail}")


def _announced(first: agent_pb2.AgentUp | Unparsable) -> str:
    """The robot id a first message announces ("" when it is no hello)."""
    return first.hello.robot_id if not isinstance(first, Unparsable) and first.WhichOneof("msg") == "hello" else ""


def _control_stats(robot: str, stats: agent_pb2.ControlStats) -> None:
    """The agent's measured control periods and overruns since its previous report, into the metrics."""
    if stats.overruns:
        metrics.CONTROL_OVERRUNS.labels(robot=robot).inc(stats.overruns)
    histogram = metrics.CONTROL_PERIOD_SECONDS.labels(robot=robot)
    for period in stats.periods:
        histogram.observe(period)


def _task_id(robot: str) -> str:
    """Sortable and unique: UTC time, robot, random suffix (also the run directory's name)."""
    return f"{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-{robot}-{secrets.token_hex(3)}"


def _snapshot(status: TaskStatus) -> TaskStatus:
    return dataclasses.replace(status, brain_calls=dict(status.brain_calls), preemptions=dict(status.preemptions),
                               events=list(status.events))
