"""One episode on one connected robot: Algorithm 1 (``orchestrator.scheduler``) driven by real RPCs.

``StartEpisode`` to the agent, then (``tri``) the Brain's first subtask, then three loops until the episode ends:
the critic loop feeds each verdict on the latest observation to the scheduler and carries out its decisions
(flush = epoch bump, reset, Brain query with m); the chunk loop asks the Cerebellum for a chunk when the agent runs
low (``dual`` asks the Brain first); the link watch ends the episode if the robot goes. Outcomes: ``succeeded``
(the Brain named the terminal subtask), ``timeout``, ``stopped``, ``failed`` (robot gone, invalid request), and
``degraded`` (a model server down or slow: the robot holds and the call is retried with backoff). The data flow,
epochs and clocks are in ``docs/architecture.md``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from collections.abc import Callable, Coroutine
from dataclasses import asdict
from typing import Any

import grpc

from orchestrator import metrics
from orchestrator.clients import ModelCallError, ModelClients
from orchestrator.events import EventHub
from orchestrator.link import RobotLink
from orchestrator.pacing import Pacer
from orchestrator.recorder import RunRecorder
from orchestrator.scheduler import BrainQuery, Decision, Scheduler
from orchestrator.session_config import SessionConfig
from orchestrator.tally import EpisodeTally, sim_time
from orchestrator.tasks import TaskState, TaskStatus
from trisystem import codec
from trisystem.v1 import agent_pb2, common_pb2
from trisystem.views import CAMERAS

HEAD_CAMERA = CAMERAS[0]
# Reports answered by their own trace records, or too frequent for the trace.
_QUIET_REPORTS = frozenset({agent_pb2.AgentReport.EPISODE_STARTED, agent_pb2.AgentReport.RESET_DONE,
                            agent_pb2.AgentReport.CONTROL_STATS})
# Events that go to ``TaskStatus.events`` (the high-rate verdicts and chunks go only to the trace and subscribers).
_STATUS_EVENTS = frozenset({"episode_start", "episode_end", "brain", "trigger", "flush", "reset", "reset_done",
                            "hold", "resume", "rpc_error", "report", "task"})


class EpisodeOver(Exception):
    """Ends an episode with ``state`` for ``reason`` (raised inside the episode's loops)."""

    def __init__(self, state: TaskState, reason: str) -> None:
        super().__init__(reason)
        self.state = state
        self.reason = reason


class Session:
    """Runs one task (one episode) on one robot. Create, then ``await run()``; ``stop()`` ends it early."""

    def __init__(self, status: TaskStatus, link: RobotLink, clients: ModelClients, scheduler: Scheduler,
                 recorder: RunRecorder, config: SessionConfig, hub: EventHub | None = None) -> None:
        self.status = status
        self.link = link
        self.clients = clients
        self.scheduler = scheduler
        self.recorder = recorder
        self.config = config
        self.hub = hub
        self.robot = link.id
        self.epoch = link.epoch  # continues above every epoch this robot has seen (its floor never goes down)
        self._t0 = time.monotonic()
        self._changed = asyncio.Event()
        self._planning = False  # a Brain query is under way: no chunk requests, no critic ticks
        self._brain_queries = 0  # Brain queries begun in this episode
        self._failing: dict[str, str] = {}  # service -> why; non-empty means the robot holds
        self._obs_count = 0  # observations received in this episode
        self._resume_at = 0  # ignore low-buffer reports before this many observations (a chunk was just sent)
        self._flushed = False  # a flush went down since the last chunk: the agent's buffer is empty, whatever it said
        self._report_waiters: dict[int, list[asyncio.Future[agent_pb2.AgentReport]]] = collections.defaultdict(list)
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=config.events_kept)
        self._seq = 0  # number of the last event published: a panel resumes its stream after the events it has
        self._stop_reason: str | None = None
        self._body: asyncio.Task[None] | None = None
        self.tally = EpisodeTally()

    # ----------------------------------------------------------------------------------------------- lifecycle
    async def run(self) -> TaskStatus:
        """Run the episode to its end and return the final status (never raises for episode failures)."""
        self.link.on_observation = self._on_observation
        self.link.on_report = self._on_report
        self.status.started_at = time.time()
        self._t0 = time.monotonic()
        self._set_state("running")
        self._event("episode_start", instruction=self.scheduler.instruction, mode=str(self.scheduler.mode),
                    scenario=self.status.scenario, seed=self.status.seed, wall=self.status.started_at,
                    scheduler={k: v for k, v in asdict(self.scheduler.config).items() if not k.endswith("_by_subtask")},
                    session=asdict(self.config))
        if self._stop_reason is not None:  # stopped before it began
            await self._finish("stopped", self._stop_reason)
            return self.status
        self._body = asyncio.create_task(self._episode())
        state: TaskState
        try:
            await self._body
            state, reason = "failed", "the episode ended without an outcome"
        except EpisodeOver as e:
            state, reason = e.state, e.reason
        except asyncio.CancelledError:
            state, reason = "stopped", self._stop_reason or "orchestrator shut down"
            if self._stop_reason is None:
                await self._finish(state, reason)
                raise
        except ModelCallError as e:
            state, reason = "failed", str(e)
        except Exception as e:  # a bug must end this episode, not the orchestrator
            state, reason = "failed", f"{type(e).__name__}: {e}"
        await self._finish(state, reason)
        return self.status

    def stop(self, reason: str = "stopped by the operator") -> None:
        """End the episode now (or before it begins); the robot holds."""
        if self._body is None:
            self._stop_reason = reason
        elif not self._body.done():
            self._stop_reason = reason
            self._body.cancel()

    async def _finish(self, state: TaskState, reason: str) -> None:
        """Hold the robot, write summary.json (and the report), then publish the final state."""
        if state == "timeout" and self._failing:
            state = "degraded"
            reason = f"time limit while degraded: {'; '.join(self._failing.values())}"
        self._bump_epoch("episode end")
        self.link.send(agent_pb2.AgentDown(stop=agent_pb2.Stop(reason=reason)))
        self.link.on_observation = None
        self.link.on_report = None
        latest = self.link.latest
        if latest is not None and latest.HasField("privileged"):
            self.status.twin_success = bool(latest.privileged.task_success)
        ended_at = time.time()
        self.status.reason = reason
        self._event("episode_end", outcome=state, reason=reason, twin_success=self.status.twin_success)
        summary = self.summary(ended_at)
        summary["outcome"] = state
        await asyncio.to_thread(self.recorder.finish, summary)  # the video encoder and the timeline take a while
        # ended_at only now: a degraded task counts as done once it has one, and its run folder must be complete
        self.status.ended_at = ended_at
        self._set_state(state)

    def summary(self, ended_at: float | None = None) -> dict[str, Any]:
        """The content of ``summary.json`` (``ended_at``: when the episode ended, if it has)."""
        return self.tally.summary(self.status, self.link, self.scheduler, self.epoch, ended_at)

    # ----------------------------------------------------------------------------------------------- the episode
    async def _episode(self) -> None:
        try:
            async with asyncio.timeout(self.config.time_limit_s):
                await self._steps()
        except TimeoutError:
            raise EpisodeOver("timeout", f"time limit of {self.config.time_limit_s:g} s") from None

    async def _steps(self) -> None:
        await self._start_agent()
        query = self.scheduler.start()  # l.1
        if query is not None:
            await self._query_brain(query)
        loops = [asyncio.create_task(c) for c in self._loops()]
        try:
            done, _ = await asyncio.wait(loops, return_when=asyncio.FIRST_EXCEPTION)
            for task in done:
                task.result()  # re-raises EpisodeOver, or the error that ended a loop
        finally:
            for task in loops:
                task.cancel()
            await asyncio.gather(*loops, return_exceptions=True)

    def _loops(self) -> list[Coroutine[Any, Any, None]]:
        """What runs side by side once the first subtask is known (the lockstep session runs one tick loop)."""
        loops = [self._chunk_loop(), self._watch_link()]
        return [*loops, self._critic_loop()] if self.scheduler.uses_critic else loops

    async def _start_agent(self) -> None:
        report = await self._command(
            agent_pb2.AgentDown(start=agent_pb2.StartEpisode(scenario=self.status.scenario, seed=self.status.seed)),
            agent_pb2.AgentReport.EPISODE_STARTED, self.config.start_timeout_s)
        if report is None:
            raise EpisodeOver("failed", f"the agent did not report EPISODE_STARTED within "
                                         f"{self.config.start_timeout_s:g} s")
        if report.kind == agent_pb2.AgentReport.COMMAND_FAILED:
            raise EpisodeOver("failed", f"the agent could not start the episode: {report.detail}")
        self._resume_at = self._obs_count + 1
        await self._until(lambda: self._obs_count >= self._resume_at)  # the Brain must see the new scene
        self.tally.scene_ready = True  # the twin's account counts from this observation on
        self.epoch = max(self.epoch, self.link.epoch)
        self._bump_epoch("episode start")  # this episode's first epoch, above the agent's floor

    async def _command(self, message: agent_pb2.AgentDown, done: int,
                       timeout: float) -> agent_pb2.AgentReport | None:
        """Send a command and wait for its ``done`` report or COMMAND_FAILED; None on timeout."""
        kinds = (done, agent_pb2.AgentReport.COMMAND_FAILED)
        waiters = [self._expect_report(kind) for kind in kinds]
        self.link.send(message)
        try:
            finished, _ = await asyncio.wait(waiters, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for kind, fut in zip(kinds, waiters, strict=True):
                fut.cancel()
                with contextlib.suppress(ValueError):
                    self._report_waiters[kind].remove(fut)
        return next(iter(finished)).result() if finished else None

    async def _watch_link(self) -> None:
        await self.link.closed.wait()
        raise EpisodeOver("failed", "the robot disconnected" + (f": {self.link.error}" if self.link.error else ""))

    # ----------------------------------------------------------------------------------------------- System Three
    async def _critic_loop(self) -> None:
        """l.3-l.4 and the preemption: the Critic on the latest observation, asynchronously to the control path."""
        pacer = Pacer(self.config.critic_hz)
        last_seen = 0
        counted_from: tuple[int, int] | None = None  # (frames, Brain queries) after the last good verdict
        backoff = self.config.backoff_initial_s

        def ready() -> bool:  # a new observation, no replan under way, no other server failing
            return (not self._planning and not (self._failing.keys() - {"critic"})
                    and self._obs_count > last_seen)

        while True:
            await self._until(ready)
            pacer.start(time.monotonic())
            seen, queries = self._obs_count, self._brain_queries
            try:
                await self._judge()
            except ModelCallError as e:
                counted_from = None
                backoff = await self._failed("critic", e, backoff)
                continue
            backoff = self.config.backoff_initial_s
            if counted_from is not None and counted_from[1] == queries and seen - counted_from[0] > 1:
                self.tally.critic_frames_skipped += seen - counted_from[0] - 1
                metrics.CRITIC_FRAMES_SKIPPED.labels(robot=self.robot).inc(seen - counted_from[0] - 1)
            counted_from = (seen, queries) if self._brain_queries == queries else None  # none if this one replanned
            last_seen = seen
            await asyncio.sleep(pacer.wait_s(time.monotonic()))

    async def _judge(self) -> None:
        """One critic tick on the latest observation: V_t, y_t <- C(O_t, g_t) (l.4), the scheduler's l.5-l.15, and
        the preemption it asks for (l.16-l.18). ``ModelCallError`` when the Critic fails."""
        obs = self.link.latest
        subtask = self.scheduler.subtask
        assert obs is not None and subtask is not None
        epoch = self.epoch
        timed = await self.clients.evaluate(obs, subtask, robot=self.robot)
        self._recovered("critic")
        try:
            verdict = codec.verdict_from_proto(timed.response.verdict)
        except ValueError as e:  # a broken answer is reported and ignored, never guessed
            self._event("rpc_error", service="critic", method="Evaluate", code="BAD_VERDICT", detail=str(e),
                        latency=timed.seconds)
            return
        self.tally.critic_evaluations += 1
        metrics.CRITIC_EVALUATIONS.labels(robot=self.robot).inc()
        stale = epoch != self.epoch or subtask != self.scheduler.subtask or self._planning
        self._event("verdict", kind=verdict.kind, value=verdict.value, bin=verdict.bin, text=verdict.text,
                    epoch=epoch, subtask=subtask, seq=obs.seq, sim_time=sim_time(obs), latency=timed.seconds,
                    dropped=stale)
        if stale:  # computed for a plan that no longer runs (docs/architecture.md, "Epochs")
            self.tally.verdicts_dropped += 1
            return
        if verdict.value is not None:
            self.status.critic_value = verdict.value
            metrics.CRITIC_VALUE.labels(robot=self.robot).set(verdict.value)
        decision = self.scheduler.on_verdict(verdict)
        if decision.withheld is not None:
            metrics.TRIGGERS_WITHHELD.labels(robot=self.robot, reason=decision.withheld).inc()
        if decision.trigger is not None:
            await self._preempt(decision)

    async def _preempt(self, decision: Decision) -> None:
        """l.16-l.18: flush A (epoch bump), reset the robot on stagnation, query the Brain with m."""
        assert decision.trigger is not None and decision.brain_query is not None
        self._planning = True
        try:
            self.status.preemptions[decision.trigger] = self.status.preemptions.get(decision.trigger, 0) + 1
            metrics.PREEMPTIONS.labels(robot=self.robot, reason=decision.trigger).inc()
            self._event("trigger", trigger=decision.trigger, memory=decision.memory, reset=decision.reset_robot,
                        subtask=self.scheduler.subtask, epoch=self.epoch, sim_time=sim_time(self.link.latest))
            self._bump_epoch(f"preemption: {decision.trigger}")
            if decision.reset_robot:
                await self._reset_robot()
            await self._query_brain(decision.brain_query)
        finally:
            self._planning = False
            self._notify()

    async def _reset_robot(self) -> None:
        self._event("reset", epoch=self.epoch)
        report = await self._command(agent_pb2.AgentDown(reset=agent_pb2.ResetRobot(epoch=self.epoch)),
                                     agent_pb2.AgentReport.RESET_DONE, self.config.reset_timeout_s)
        if report is None:
            self._event("reset_done", epoch=self.epoch, ok=False, detail="no RESET_DONE before the timeout")
        else:
            self._event("reset_done", epoch=self.epoch, ok=report.kind == agent_pb2.AgentReport.RESET_DONE,
                        detail=report.detail)
        after = self._obs_count
        await self._until(lambda: self._obs_count > after)  # the Brain sees the robot after the reset

    # ----------------------------------------------------------------------------------------------- System Two
    async def _query_brain(self, query: BrainQuery) -> float:
        """g_t <- Brain(O_t, l, m), retried with backoff while the Brain is down; ends the episode on the terminal
        subtask. Returns the Brain's model seconds."""
        self._brain_queries += 1
        backoff = self.config.backoff_initial_s
        while True:
            obs = self.link.latest
            assert obs is not None
            try:
                timed = await self.clients.plan(obs, self.scheduler.instruction, query.memory, robot=self.robot)
            except ModelCallError as e:
                if e.code == grpc.StatusCode.ABORTED:  # no plan: counted, logged, asked again on a newer frame
                    metrics.BRAIN_NO_PLAN.labels(robot=self.robot).inc()
                    self.tally.no_plans += 1
                backoff = await self._failed("brain", e, backoff)
                continue
            break
        self._recovered("brain")
        answer = timed.response.subtask
        self.status.brain_calls[query.reason] = self.status.brain_calls.get(query.reason, 0) + 1
        metrics.BRAIN_CALLS.labels(robot=self.robot, reason=query.reason).inc()
        self._event("brain", reason=query.reason, memory=query.memory, subtask=answer, seq=obs.seq,
                    latency=timed.seconds, model_seconds=timed.response.model_seconds)
        try:
            self.scheduler.on_brain_answer(answer)
        except ValueError as e:
            raise EpisodeOver("failed", str(e)) from e
        if not self.tally.subtasks or self.tally.subtasks[-1] != answer:
            self.tally.subtasks.append(answer)
        self.status.current_subtask = answer
        self._notify()
        if self.scheduler.terminal:
            raise EpisodeOver("succeeded", f"the Brain answered {answer!r}")
        return timed.response.model_seconds

    # ----------------------------------------------------------------------------------------------- System One
    def _chunk_wanted(self) -> bool:
        obs = self.link.latest
        return (obs is not None and not self._planning and not (self._failing.keys() - {"cerebellum"})
                and (self._flushed or (self._obs_count >= self._resume_at
                                       and obs.actions_buffered < self.config.low_water)))

    async def _chunk_loop(self) -> None:
        """l.20-l.21: A <- Cerebellum(O_t, s_t, g_t) whenever the agent's buffer runs low; one request in flight."""
        backoff = self.config.backoff_initial_s
        plan = True  # dual: a fresh subtask per chunk, not per retry of a failed Act
        while True:
            await self._until(self._chunk_wanted)
            query = self.scheduler.chunk_query() if plan else None
            if query is not None:  # dual: a fresh subtask for every chunk
                self._planning = True
                try:
                    await self._query_brain(query)
                finally:
                    self._planning = False
            obs = self.link.latest
            subtask = self.scheduler.subtask
            assert obs is not None and subtask is not None
            epoch = self.epoch
            try:
                timed = await self.clients.act(obs, subtask, epoch, robot=self.robot, horizon=self.config.horizon)
            except ModelCallError as e:
                plan = False
                backoff = await self._failed("cerebellum", e, backoff)
                continue
            plan = True
            backoff = self.config.backoff_initial_s
            self._recovered("cerebellum")
            self._deliver_chunk(timed.response, subtask, obs.seq, timed.seconds)

    def _deliver_chunk(self, chunk: common_pb2.ActionChunk, subtask: str, seq: int, latency: float) -> None:
        reason = None
        if chunk.epoch < self.epoch:
            reason = "stale_epoch"  # a replan happened while it was computed (docs/architecture.md, "Epochs")
        elif chunk.epoch != self.epoch:
            reason = "wrong_epoch"
        else:
            try:
                n = codec.chunk_from_proto(chunk, action_dim=int(self.link.hello.action_dim) or 14).shape[0]
            except codec.CodecError as e:
                reason = "invalid"
                self._event("rpc_error", service="cerebellum", method="Act", code="BAD_CHUNK", detail=str(e),
                            latency=latency)
            else:
                if n == 0:
                    reason = "invalid"
        if reason is not None:
            self.tally.chunks_discarded[reason] = self.tally.chunks_discarded.get(reason, 0) + 1
            metrics.CHUNKS_DISCARDED.labels(robot=self.robot, reason=reason).inc()
            self._event("chunk", epoch=chunk.epoch, subtask=subtask, seq=seq, latency=latency, executed=False,
                        reason=reason)
            return
        chunk.subtask = subtask
        self.link.send(agent_pb2.AgentDown(chunk=chunk))
        self.tally.chunks_sent += 1
        self.tally.actions_sent += n
        self._flushed = False
        # Observations captured before the chunk reached the agent still report a low buffer: skip them.
        self._resume_at = self._obs_count + 2
        self._event("chunk", epoch=chunk.epoch, subtask=subtask, seq=seq, latency=latency, executed=True,
                    actions=n, model_seconds=chunk.model_seconds)

    # ----------------------------------------------------------------------------------------------- plumbing
    def _bump_epoch(self, why: str) -> None:
        """A <- {}: a new epoch; the agent drops every buffered action of an older one."""
        self.epoch += 1
        self.status.epoch = self.epoch
        metrics.EPOCH.labels(robot=self.robot).set(self.epoch)
        self.link.send(agent_pb2.AgentDown(flush=agent_pb2.Flush(epoch=self.epoch)))
        self._flushed = True
        self._event("flush", epoch=self.epoch, why=why)

    async def _failed(self, service: str, e: ModelCallError, backoff: float) -> float:
        """A failed model call: record it; a permanent failure propagates, a retryable one holds the robot and
        waits ``backoff`` seconds. Returns the next (doubled, capped) backoff."""
        self._rpc_error(e)
        if not e.retryable:
            raise e
        self._hold(service, str(e))
        await asyncio.sleep(backoff)
        return min(2 * backoff, self.config.backoff_max_s)

    def _hold(self, service: str, reason: str) -> None:
        """A model server failed: the robot holds until it answers again."""
        if service in self._failing:
            return
        self._failing[service] = f"{service}: {reason}"
        self.tally.degraded.append({"service": service, "reason": reason, "t": self._t()})
        self._bump_epoch(f"hold: {service} failed")
        self.status.reason = "; ".join(self._failing.values())
        self._event("hold", service=service, reason=reason)
        self._set_state("degraded")

    def _recovered(self, service: str) -> None:
        if self._failing.pop(service, None) is None:
            return
        self._event("resume", service=service)
        self.status.reason = "; ".join(self._failing.values())
        if not self._failing:
            self._set_state("running")
        self._notify()

    def _rpc_error(self, e: ModelCallError) -> None:
        self._event("rpc_error", service=e.service, method=e.method, code=e.code.name, detail=e.detail,
                    latency=e.seconds)

    def _on_observation(self, obs: common_pb2.Observation) -> None:
        self._obs_count += 1
        if self._obs_count % self.config.record_every == 0:
            for img in obs.images:
                if img.camera == HEAD_CAMERA:
                    with contextlib.suppress(codec.CodecError):  # a bad frame costs the video one frame
                        self.recorder.frame(self._t(), codec.image_from_proto(img))
        if obs.HasField("privileged") and (change := self.tally.twin_change(obs.privileged)):
            self._event("twin", **change)  # for the evaluator, never for a decision
        if (end := self.tally.evaluator_end(obs, self.config.end_after_success_s)) is not None:
            self.stop(end)
        self._notify()

    def _on_report(self, report: agent_pb2.AgentReport) -> None:
        for fut in self._report_waiters.pop(report.kind, []):
            if not fut.done():
                fut.set_result(report)
        if report.kind not in _QUIET_REPORTS:
            self._event("report", kind=agent_pb2.AgentReport.Kind.Name(report.kind), detail=report.detail,
                        epoch=report.epoch)
        self._notify()

    def _expect_report(self, kind: int) -> asyncio.Future[agent_pb2.AgentReport]:
        fut: asyncio.Future[agent_pb2.AgentReport] = asyncio.get_running_loop().create_future()
        self._report_waiters[kind].append(fut)
        return fut

    def _notify(self) -> None:
        """Wake everything waiting in ``_until``."""
        self._changed.set()
        self._changed = asyncio.Event()

    async def _until(self, predicate: Callable[[], bool]) -> None:
        while not predicate():
            await self._changed.wait()

    def _t(self) -> float:
        return time.monotonic() - self._t0

    def _set_state(self, state: TaskState) -> None:
        if self.status.state != state:
            self.status.state = state
            self._event("task", state=state, reason=self.status.reason)

    def _event(self, event_type: str, /, **fields: Any) -> None:
        record = {"type": event_type, "t": round(self._t(), 4), **fields}
        self.recorder.record(record)
        self._seq += 1
        published = {**record, "seq": self._seq, "task": self.status.id, "robot": self.robot}
        if event_type in _STATUS_EVENTS:
            self._events.append(published)
            self.status.events = list(self._events)
        if self.hub is not None:
            self.hub.publish(published)
