"""The control panel's REST API and web page, as one FastAPI router over the orchestrator's control API.

Reads are open (the server binds to loopback by default); every mutating endpoint needs the bearer token. No CORS
headers are sent, so a page from another origin can neither read the API nor send it an ``Authorization`` header.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent

from orchestrator.api.auth import BearerAuth, resolve_token
from orchestrator.api.schemas import (
    Options,
    Problem,
    RobotId,
    RobotOut,
    TaskCreate,
    TaskCreated,
    TaskOut,
    default_instruction,
    finite,
)
from orchestrator.tasks import Mode, RobotBusy, UnknownRobot, UnknownTask
from trisystem import vocabulary
from trisystem.progress import TAU_SUCC

if TYPE_CHECKING:
    from orchestrator.service import Orchestrator

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
# The page's files, by name; nothing else under /static is served.
STATIC_FILES = {"app.js": "text/javascript", "chart.js": "text/javascript", "style.css": "text/css"}

TaskId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_.:-]{1,128}$", description="task id")]
RobotPath = Annotated[RobotId, PathParam(description="robot id")]
ResumeAfter = Annotated[int | None, Query(ge=0, description="replay the kept events with a larger seq first")]
LastEventId = Annotated[int | None, Header(ge=0, description="sent by a reconnecting EventSource; wins over after")]

_UNAUTHORIZED: dict[int | str, dict[str, Any]] = {
    401: {"model": Problem, "description": "missing or invalid bearer token"}}
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": Problem, "description": "unknown task or robot"}}

# OpenAPI links: the id a start returns is the task_id of these operations.
_TASK_LINKS = {name: {"operationId": name, "parameters": {"task_id": "$response.body#/id"}}
               for name in ("get_task", "stop_task", "task_events")}


def _message(error: Exception) -> str:
    # KeyError subclasses quote their argument in str(); the first argument is the readable message.
    return str(error.args[0]) if error.args else type(error).__name__


def router(orch: Orchestrator, token: str | None = None) -> APIRouter:
    """The panel's routes over ``orch``. ``token`` None resolves it (env, file, or generated and printed once).

    Every handler is ``async``: it runs on the orchestrator's event loop, never on a worker thread, so it reads the
    orchestrator's state between its updates, not in the middle of one.
    """
    auth = BearerAuth(token if token is not None else resolve_token())
    api = APIRouter()
    needs_token = [Depends(auth)]

    async def known_task(task_id: TaskId) -> None:
        try:
            orch.task(task_id)
        except UnknownTask as e:
            raise HTTPException(status.HTTP_404_NOT_FOUND, _message(e)) from e

    def finished(task_id: str) -> bool:
        try:
            return orch.task(task_id).done
        except UnknownTask:  # forgotten while streaming: it is long over
            return True

    @api.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    @api.get("/static/{name}", include_in_schema=False)
    async def static(name: str) -> FileResponse:
        if name not in STATIC_FILES:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no static file {name!r}")
        return FileResponse(WEB_DIR / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})

    @api.get("/api/options", tags=["panel"], operation_id="options")
    async def options() -> Options:
        """The modes and scenarios a task can use, the default instruction and the default completion threshold."""
        return Options(modes=list(Mode), scenarios=list(vocabulary.load().scenarios), instruction=default_instruction(),
                       tau_succ=TAU_SUCC)

    @api.post("/api/tasks", status_code=status.HTTP_201_CREATED, tags=["tasks"], operation_id="start_task",
              dependencies=needs_token,
              responses={201: {"links": _TASK_LINKS}, **_UNAUTHORIZED, **_NOT_FOUND,
                         409: {"model": Problem, "description": "the robot already runs a task"}})
    async def start_task(body: TaskCreate) -> TaskCreated:
        """Start an episode on a connected robot."""
        try:
            task_id = await orch.start_task(body.to_request())
        except UnknownRobot as e:
            raise HTTPException(status.HTTP_404_NOT_FOUND, _message(e)) from e
        except RobotBusy as e:
            raise HTTPException(status.HTTP_409_CONFLICT, _message(e)) from e
        except ValueError as e:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, _message(e)) from e
        return TaskCreated(id=task_id)

    @api.post("/api/tasks/{task_id}/stop", tags=["tasks"], operation_id="stop_task", dependencies=needs_token,
              responses={**_UNAUTHORIZED, **_NOT_FOUND})
    async def stop_task(task_id: TaskId) -> TaskOut:
        """Stop a task (the robot holds); a finished task is returned as it is."""
        try:
            return TaskOut.of(await orch.stop_task(task_id))
        except UnknownTask as e:
            raise HTTPException(status.HTTP_404_NOT_FOUND, _message(e)) from e

    @api.get("/api/tasks", tags=["tasks"], operation_id="list_tasks")
    async def list_tasks() -> list[TaskOut]:
        """Every task, newest first."""
        return [TaskOut.of(t) for t in orch.tasks()]

    @api.get("/api/tasks/{task_id}", tags=["tasks"], operation_id="get_task", responses=_NOT_FOUND)
    async def get_task(task_id: TaskId) -> TaskOut:
        """One task: state, current subtask, critic value, epoch, Brain calls and preemptions by reason, events."""
        try:
            return TaskOut.of(orch.task(task_id))
        except UnknownTask as e:
            raise HTTPException(status.HTTP_404_NOT_FOUND, _message(e)) from e

    @api.get("/api/tasks/{task_id}/events", tags=["tasks"], operation_id="task_events",
             response_class=EventSourceResponse, responses=_NOT_FOUND, dependencies=[Depends(known_task)])
    async def task_events(task_id: TaskId, after: ResumeAfter = None,
                          last_event_id: LastEventId = None) -> AsyncIterator[ServerSentEvent]:
        """Server-sent events of one task (verdict, brain, trigger, chunk, rpc, task, ...) until it ends. Each has
        its ``seq`` as SSE id; ``after`` (or a reconnecting browser's Last-Event-ID) first replays the kept events
        numbered above it, so nothing between a status snapshot and the stream is lost."""
        if finished(task_id):
            return
        # finished() is True for a forgotten task, and nothing awaits between it and subscribe(): the task is known.
        resume = last_event_id if last_event_id is not None else after
        async for event in orch.subscribe(task_id, after=resume):
            # One SSE event type ("message"): the event dict carries its own "type", so new types need no page change.
            yield ServerSentEvent(data=finite(event), id=str(event["seq"]))
            # The last event of a task is the "task" event of its final state (it follows "episode_end").
            if event.get("type") == "task" and finished(task_id):
                return

    @api.get("/api/robots", tags=["robots"], operation_id="list_robots")
    async def list_robots() -> list[RobotOut]:
        """The connected robot agents."""
        return [RobotOut.of(r) for r in orch.robots()]

    @api.get("/api/robots/{robot}/frame.jpg", tags=["robots"], operation_id="robot_frame", response_class=Response,
             responses={200: {"content": {"image/jpeg": {}}, "description": "the latest head-camera frame"},
                        **_NOT_FOUND})
    async def frame(robot: RobotPath) -> Response:
        """The latest head-camera frame of a connected robot, as JPEG."""
        try:
            jpeg = orch.latest_frame(robot)
        except UnknownRobot as e:
            raise HTTPException(status.HTTP_404_NOT_FOUND, _message(e)) from e
        if jpeg is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"robot {robot!r} has sent no frame yet")
        return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    return api
