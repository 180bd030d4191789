"""The simulated clock (docs/architecture.md, "Clocks"): one episode in lockstep with a lockstep agent.

The agent sends the observation of control tick t and waits. ``LockstepSession`` resolves, in this order, what is
due by tick t, then sends ``Step{t}`` and the agent executes tick t (one action, or a hold):

1. a Cerebellum chunk whose charged time is over is delivered (``Session._deliver_chunk``: a chunk of an epoch a
   preemption made stale is discarded, as on the wall clock);
2. while a Brain answer's charged time runs, nothing else is asked (the robot executes what it holds, or holds);
3. ``tri``, on every ``critic_every``-th tick: the Critic judges tick t's frame and its verdict takes effect at tick
   t: a preemption flushes before tick t's action, and a stagnation reset and the Brain's answer come before it too
   (the agent observes tick t again after a reset);
4. when the agent holds fewer than ``low_water`` actions (or a flush emptied it) and no chunk is on its way: in
   ``dual`` the Brain first, then ``Cerebellum.Act`` on tick t's frame; its chunk arrives at t + its charge.

The charge of a Brain or Cerebellum answer is ``zero`` ticks (the answer arrives at the tick it was asked for) or
its ``measured`` model time, ceil(model seconds x control rate), from the server's own measure. With ``zero`` the
same seed and backends give the same trace whatever the machine's load; ``measured`` ties it to the machine. The
time limit counts ticks. The noise of a sampling Cerebellum is seeded from the episode (scenario, seed, mode), the
epoch counted from the episode's first and the tick, never from the robot or the wall clock. Every trace record
carries the tick it happened at.
"""

from __future__ import annotations

import asyncio
import hashlib
import math
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from orchestrator.clients import ModelCallError, Timed
from orchestrator.scheduler import BrainQuery
from orchestrator.session import EpisodeOver, Session
from trisystem.v1 import agent_pb2, common_pb2

# Wall seconds one tick may take (a frame that does not come, a model server down) before the episode ends as on the
# wall clock's time limit: ``timeout``, or ``degraded`` while a server fails.
STALL_S = 120.0


@dataclass(frozen=True)
class _InFlight:
    """A chunk that has been computed and arrives at tick ``due``."""

    due: int
    timed: Timed[common_pb2.ActionChunk]
    subtask: str
    seq: int


class LockstepSession(Session):
    """``Session`` on the simulated clock: one tick loop instead of the wall clock's three loops."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.tick = 0  # the tick the agent waits to execute
        self._hz = float(self.link.hello.control_hz) or 20.0
        self._first_epoch = self.epoch
        self._busy_until = 0  # a Brain answer's charge runs until this tick
        self._in_flight: _InFlight | None = None
        self._planned = False  # dual: the Brain has answered for the next chunk
        self.held_ticks = 0  # ticks the agent held with nothing to execute
        self._watchdog: asyncio.Timeout | None = None

    def _loops(self) -> list[Coroutine[Any, Any, None]]:
        return [self._tick_loop(), self._watch_link()]

    async def _episode(self) -> None:
        self._event("clock", clock="sim", control_hz=self._hz, charge=self.config.charge,
                    critic_every=self.config.critic_every, first_epoch=self._first_epoch)
        try:  # the time limit counts ticks (``_tick_loop``); the wall clock only bounds one tick
            async with asyncio.timeout(STALL_S) as self._watchdog:
                await self._steps()
        except TimeoutError:
            raise EpisodeOver("timeout", f"tick {self.tick} took over {STALL_S:g} s of wall time") from None

    async def _tick_loop(self) -> None:
        limit = math.ceil(self.config.time_limit_s * self._hz - 1e-9)
        while True:
            await self._frame()
            if self.tick >= limit:
                raise EpisodeOver("timeout", f"time limit of {self.config.time_limit_s:g} s ({limit} ticks)")
            sent = self.tally.chunks_sent
            await self._resolve()
            latest = self.link.latest
            assert latest is not None
            if self._flushed or (latest.actions_buffered == 0 and self.tally.chunks_sent == sent):
                self.held_ticks += 1
            self.link.send(agent_pb2.AgentDown(step=agent_pb2.Step(tick=self.tick)))
            self.tick += 1
            assert self._watchdog is not None
            self._watchdog.reschedule(asyncio.get_running_loop().time() + STALL_S)

    async def _frame(self) -> None:
        """Wait for the observation of the current tick."""
        await self._until(lambda: self.link.latest is not None and self.link.latest.tick == self.tick)

    async def _resolve(self) -> None:
        """Steps 1-4 of the module doc for the current tick."""
        sent = self.tally.chunks_sent
        self._deliver_due()
        if self._busy_until > self.tick:
            return
        if self.scheduler.uses_critic and self.tick % self.config.critic_every == 0:
            await self._retrying("critic", self._judge)
        latest = self.link.latest
        assert latest is not None
        # the observation counts the buffer before this tick's delivery; a flush empties it whatever it counted
        low = self._flushed or (latest.actions_buffered < self.config.low_water and self.tally.chunks_sent == sent)
        if self._busy_until > self.tick or self._in_flight is not None or not low:
            return
        query = self.scheduler.chunk_query()
        if query is not None and not self._planned:
            await self._query_brain(query)
            self._planned = True
            if self._busy_until > self.tick:
                return
        self._planned = False
        await self._retrying("cerebellum", self._request_chunk)
        self._deliver_due()

    async def _request_chunk(self) -> None:
        obs = self.link.latest
        subtask = self.scheduler.subtask
        assert obs is not None and subtask is not None
        epoch = self.epoch
        timed = await self.clients.act(obs, subtask, epoch, robot=self.robot, horizon=self.config.horizon,
                                       sample_seed=self._sample_seed(epoch))
        self._recovered("cerebellum")
        self._in_flight = _InFlight(self.tick + self._charge(timed.response.model_seconds), timed, subtask, obs.seq)

    def _deliver_due(self) -> None:
        chunk = self._in_flight
        if chunk is not None and chunk.due <= self.tick:
            self._in_flight = None
            self._deliver_chunk(chunk.timed.response, chunk.subtask, chunk.seq, chunk.timed.seconds)

    async def _query_brain(self, query: BrainQuery) -> float:
        seconds = await super()._query_brain(query)
        self._busy_until = self.tick + self._charge(seconds)
        return seconds

    async def _retrying(self, service: str, call: Callable[[], Awaitable[None]]) -> None:
        """``call`` until it succeeds; a failure holds the robot (the twin waits) and is retried with backoff."""
        backoff = self.config.backoff_initial_s
        while True:
            try:
                return await call()
            except ModelCallError as e:
                backoff = await self._failed(service, e, backoff)

    def _charge(self, model_seconds: float) -> int:
        """The ticks an answer that took ``model_seconds`` costs."""
        return 0 if self.config.charge == "zero" else math.ceil(model_seconds * self._hz)

    def _sample_seed(self, epoch: int) -> int:
        """A nonzero seed for a sampling Cerebellum, from the episode and the request (module doc)."""
        s = self.status
        key = f"{s.scenario}|{s.seed}|{s.mode}|{epoch - self._first_epoch}|{self.tick}".encode()
        return 1 + int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") % 0x7FFFFFFE

    def _event(self, event_type: str, /, **fields: Any) -> None:
        super()._event(event_type, tick=self.tick, **fields)

    def summary(self, ended_at: float | None = None) -> dict[str, Any]:
        """``Session.summary`` with the simulated clock's own figures."""
        return {**super().summary(ended_at), "clock": "sim", "ticks": self.tick, "charge": self.config.charge,
                "critic_every": self.config.critic_every, "held_empty_ticks": self.held_ticks}
