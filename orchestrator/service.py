"""The orchestrator service: the AgentLink gRPC server, the connected robots, and their tasks.

``Orchestrator`` is the control API documented in ``orchestrator.tasks`` (the REST panel is built on it). It lives in
one asyncio loop: ``await orch.start(host, port)`` serves ``AgentLink`` (agents dial in, one stream per robot, the
first message a hello), ``await orch.shutdown()`` stops every task and the server.
"""

from __future__ import annotations

import asyncio
import dataclasses
import importlib
import importlib.util
import logging
import os
import secrets
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import grpc.aio

from orchestrator import metrics
from orchestrator.clients import MAX_MESSAGE_BYTES, Deadlines, Endpoints, ModelClients
from orchestrator.events import EventHub
from orchestrator.link import RobotLink
from orchestrator.recorder import FrameSink, RunRecorder
from orchestrator.scheduler import Scheduler, SchedulerConfig
from orchestrator.session import HEAD_CAMERA, Session, SessionConfig
from orchestrator.tasks import RobotBusy, RobotInfo, TaskRequest, TaskStatus, UnknownRobot, UnknownTask
from orchestrator.uplink import Uplink, UplinkError, check_hello
from trisystem import codec, defaults, vocabulary
from trisystem.v1 import agent_pb2, agent_pb2_grpc
from trisystem.wire import Unparsable, generic_handler, status_details

JPEG_QUALITY = 85

log = logging.getLogger("trisystem.orchestrator")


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
    tasks_kept: int = 500  # finished tasks kept in memory for the API (their run dirs stay on disk)
    reports: bool = True  # head-camera video and timeline PNG per run (orchestrator.report), where available


class Orchestrator:
    """Connected robots and their tasks; see ``orchestrator.tasks`` for the API contract."""

    def __init__(self, config: OrchestratorConfig | None = None) -> None:
        self.config = config or OrchestratorConfig()
        self.vocab = vocabulary.load(self.config.task)
        self.hub = EventHub()
        self._links: dict[str, RobotLink] = {}
        self._sessions: dict[str, Session] = {}
        self._runners: dict[str, asyncio.Task[TaskStatus]] = {}
        self._busy: dict[str, str] = {}  # robot -> running task id
        self._epochs: dict[str, int] = {}  # robot -> highest epoch of its past connections
        self._jpeg_cache: dict[str, tuple[int, bytes]] = {}
        self._clients: ModelClients | None = None
        self._server: grpc.aio.Server | None = None
        self.link_port: int | None = None

    # ----------------------------------------------------------------------------------------------- process
    async def start(self, host: str = "127.0.0.1", port: int = defaults.LINK_PORT) -> int:
        """Open the model-server channels and serve AgentLink on ``host:port`` (0 picks a port); the bound port."""
        self._clients = ModelClients(self.config.endpoints, self.config.deadlines)
        self._server = grpc.aio.server(options=[("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                                                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)])
        service = AgentLinkService(self)
        self._server.add_generic_rpc_handlers((generic_handler(agent_pb2.DESCRIPTOR.services_by_name["AgentLink"],
                                                               {"Connect": service.Connect}),))
        bound = self._server.add_insecure_port(f"{host}:{port}")
        if bound == 0:
            raise OSError(f"cannot listen on {host}:{port}")
        await self._server.start()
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
        if self._clients is not None:
            await self._clients.close()
        self.hub.close()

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
        run_dir = (self.config.home or trisystem_home()) / "runs" / task_id
        status = TaskStatus(id=task_id, robot=request.robot, instruction=request.instruction, mode=request.mode,
                            scenario=request.scenario, seed=int(request.seed), run_dir=str(run_dir))
        session = Session(status, link, self._clients, scheduler, self._recorder(run_dir), session_config,
                          hub=self.hub)
        self._sessions[task_id] = session
        self._busy[request.robot] = task_id
        self._runners[task_id] = asyncio.create_task(self._run(session), name=f"task {task_id}")
        self._forget_old_tasks()
        return task_id

    async def stop_task(self, task_id: str) -> TaskStatus:
        """Stop a task and wait until it has ended; a finished task is returned as it is."""
        session = self._session(task_id)
        session.stop()
        runner = self._runners.get(task_id)
        if runner is not None and not runner.done():
            await asyncio.wait([runner])
        return _snapshot(session.status)

    def tasks(self) -> list[TaskStatus]:
        """Every task kept, newest first."""
        return [_snapshot(s.status) for s in reversed(self._sessions.values())]

    def task(self, task_id: str) -> TaskStatus:
        """One task; ``UnknownTask``."""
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
        session = self._session(task_id)
        return self.hub.subscribe(task_id, backlog=lambda: [e for e in session.status.events if e["seq"] > after])

    def health(self) -> dict[str, Any]:
        """For ``/api/health``."""
        return {"status": "ok", "link_port": self.link_port, "robots": sorted(self._links),
                "running": dict(self._busy), "tasks": len(self._sessions)}

    # ----------------------------------------------------------------------------------------------- internals
    async def _run(self, session: Session) -> TaskStatus:
        try:
            return await session.run()
        finally:
            if self._busy.get(session.robot) == session.status.id:
                del self._busy[session.robot]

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
        finished = [tid for tid, r in self._runners.items() if r.done()]
        for tid in finished[:max(0, len(self._sessions) - self.config.tasks_kept)]:
            del self._sessions[tid]
            del self._runners[tid]

    def register(self, link: RobotLink) -> None:
        """An agent said hello. A robot that reconnects replaces its old stream."""
        old = self._links.get(link.id)
        if old is not None:
            old.close()
            self._epochs[link.id] = max(self._epochs.get(link.id, 0), old.epoch)
        link.epoch = max(link.epoch, self._epochs.get(link.id, 0))
        self._links[link.id] = link
        self.hub.publish({"type": "robot", "robot": link.id, "connected": True, "t": 0.0})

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
        try:
            if isinstance(first, Unparsable):
                raise UplinkError("unparsable", f"message 1 is {first.reason}")
            if first.WhichOneof("msg") != "hello":
                raise UplinkError("no_hello", "the first message on AgentLink must be a hello")
            check_hello(first.hello)
        except UplinkError as e:
            _refuse(context, "", e)
            return
        link = RobotLink(first.hello, peer=context.peer())
        self.orch.register(link)
        reader = asyncio.create_task(self._read(request_iterator, link, Uplink(first.hello)))
        try:
            async for message in link.outgoing():
                yield message
        finally:
            reader.cancel()
            link.close()
            self.orch.unregister(link)
        if link.error is not None:
            _refuse(context, link.id, link.error)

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
        finally:
            link.close()


def _refuse(context: grpc.aio.ServicerContext, robot: str, error: UplinkError) -> None:
    """Make the stream end with INVALID_ARGUMENT naming what was wrong, counted and logged. The status is set, not
    raised with ``context.abort``: that exception's traceback cycle kept the refused messages alive until a full
    garbage collection."""
    metrics.LINK_REFUSED.labels(robot=robot, reason=error.reason).inc()
    log.warning("agent link from %s (robot %r) refused: %s", context.peer(), robot, status_details(str(error)))
    context.set_code(grpc.StatusCode.INVALID_ARGUMENT)
    context.set_details(status_details(str(error)))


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
