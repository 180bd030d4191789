"""The robot agent runtime: three small loops around one robot (docs/architecture.md, "Data flow").

- the **link** thread (``robot_agent.link``) dials the orchestrator and turns ``AgentDown`` messages into buffer
  and robot commands;
- the **capture** thread observes the robot right after an actuation, at most at ``capture_hz`` and only once the
  previous observation is on the wire, and offers it to the link's latest-only mailbox;
- the **execute** loop runs at the control rate on absolute deadlines (SCHED_FIFO where allowed), pops one action
  from the epoch-aware buffer, clamps it and applies it (``robot_agent.guard``). It never waits on a camera, the
  network or a model: with nothing to execute (empty buffer, link lost, a rejected chunk) it holds the last command.

A chunk replaces what is buffered and starts at the action aligned with "now" (the actions executed since the
observation it answers was captured are skipped), so a chunk requested while the buffer runs low continues the
motion instead of rewinding it.

Every tick is logged with the epoch of the action it executed (in memory, and as JSON lines when configured), and so
are the chunks that arrived, the flushes, resets, episode starts and stops, the link's changes, and each hold that
began with the moment and cause of the buffer running dry (``robot_agent.records``); the execute loop's measured
periods and overruns go to the orchestrator as ``CONTROL_STATS`` reports, and every
refused chunk and limited action is counted on the agent's metrics (``robot_agent.metrics``, served on
``metrics_port`` when set).

With ``lockstep`` (the simulated clock, ``robot_agent.lockstep``) one thread does it all in turn: observe, send the
observation, wait for the orchestrator's ``Step`` for that tick, execute the tick (an action or a hold), observe
again. Resets and new episodes run between ticks and are followed by a fresh observation of the same tick.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_agent.guard import ActionGuard
from robot_agent.link import AgentLinkClient, LinkConfig
from robot_agent.lockstep import StepGate
from robot_agent.metrics import AgentMetrics
from robot_agent.records import ActionLog, ChunkRecord, HoldRecord, LinkRecord, LoopStats, TickRecord
from robot_agent.robot import Robot
from robot_agent.safety import ActionRejected
from trisystem import codec, defaults
from trisystem.memory import release_free_memory
from trisystem.v1 import agent_pb2

log = logging.getLogger(__name__)

Report = agent_pb2.AgentReport


@dataclass
class AgentConfig:
    """How the agent runs. ``control_hz`` defaults to the robot's."""

    robot_id: str = defaults.ROBOT_ID
    robot_kind: str = "twin"
    link: LinkConfig = field(default_factory=LinkConfig)
    control_hz: float | None = None
    capture_hz: float = 20.0  # upper bound; capture also waits until the previous observation was sent
    stats_every_s: float = 1.0  # how often CONTROL_STATS goes up
    jpeg_quality: int | None = None  # None: raw frames (docs/architecture.md, "Data flow"); set for links between hosts
    log_path: Path | None = None  # JSON lines of every tick, for tests and offline checks
    # Ticks kept in memory: 5 min at 20 Hz, ≈4 MB at ≈0.7 kB a tick (``log_path`` keeps every one).
    log_capacity: int = 6_000
    metrics_host: str = "127.0.0.1"
    metrics_port: int | None = None  # serve /metrics here (0 picks a free port); None: not served
    # Scheduling of the execute loop: SCHED_FIFO at this priority where the OS allows it (None: leave it), and a
    # shorter GIL switch interval so the loop waits less behind frame encoding. ``capture_nice`` > 0 lowers the
    # capture thread instead; off by default because a robot that holds a lock while it reads its cameras (the
    # twin renders under its lock) would then keep the control thread waiting longer (priority inversion).
    realtime_priority: int | None = 10
    capture_nice: int = 0
    gil_switch_interval_s: float | None = 0.001
    lockstep: bool = False  # the simulated clock: a tick runs only on the orchestrator's Step (module doc)


class Agent:
    """Drives one ``Robot`` from an orchestrator's plans. ``start()`` spawns the threads, ``stop()`` ends them."""

    def __init__(self, robot: Robot, config: AgentConfig | None = None) -> None:
        self.robot = robot
        self.config = config or AgentConfig()
        spec = robot.spec
        self.period = 1.0 / (self.config.control_hz or spec.control_hz)
        self.metrics = AgentMetrics(self.config.robot_id)
        self.metrics_port: int | None = None
        self.guard = ActionGuard(spec, self.period, self.metrics)
        self.safety = self.guard.safety
        self.buffer = self.guard.buffer
        self.log = ActionLog(self.config.log_capacity, self.config.log_path)
        self.stats = LoopStats()
        self.rejected = 0
        self.chunks_refused = 0
        self.chunks: collections.deque[ChunkRecord] = collections.deque(maxlen=10_000)  # arrivals, newest last
        self.links: collections.deque[LinkRecord] = collections.deque(maxlen=10_000)
        self.holds: collections.deque[HoldRecord] = collections.deque(maxlen=10_000)
        self._robot_commands: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # The hold target. Unknown until the capture thread has read the robot's state once: only that thread
        # observes (a twin's renderer belongs to the thread that made it); until then nothing is commanded.
        self._command: np.ndarray | None = None
        self._state_wanted_after: float | None = 0.0  # adopt the state of an observation captured after this
        self._adopt: np.ndarray | None = None
        self._last_epoch = 0
        self._last_tick = -1  # the tick that executed the last action
        self._executed_total = 0
        self._seq = 0
        # executed-action count at each recent observation's capture: aligns a chunk with "now" on arrival
        self._exec_at_seq: collections.OrderedDict[int, int] = collections.OrderedDict()
        self._seq_lock = threading.Lock()
        self._was_executing = False
        self._tick_done = threading.Event()  # set after each tick's actuation; the capture thread phase-locks to it
        self.gate = StepGate()
        self._frame_due = True  # lockstep: the current tick's observation is still to be sent
        hello = agent_pb2.AgentHello(robot_id=self.config.robot_id, robot_kind=self.config.robot_kind,
                                     cameras=list(spec.cameras), state_dim=spec.action_dim,
                                     action_dim=spec.action_dim, control_hz=1.0 / self.period,
                                     lockstep=self.config.lockstep)
        self.link = AgentLinkClient(self.config.link, hello, self._on_message, self._on_connection)

    # ---- lifecycle -------------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the execute loop, the capture thread and the link (lockstep: the one lockstep loop and the link)."""
        if self.config.gil_switch_interval_s is not None:
            sys.setswitchinterval(self.config.gil_switch_interval_s)  # process-wide; the agent owns its process
        if self.config.metrics_port is not None:
            self.metrics_port = self.metrics.start_http(self.config.metrics_host, self.config.metrics_port)
        loops = (((self._lockstep_loop, "agent-lockstep"),) if self.config.lockstep else
                 ((self._execute_loop, "agent-execute"), (self._capture_loop, "agent-capture")))
        for target, name in loops:
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self.link.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the link and the loops (the robot keeps its last command); does not close the robot."""
        self._stop.set()
        self.link.stop(timeout)
        for t in self._threads:
            t.join(timeout)
        self.log.close()
        self.metrics.stop_http()

    def request_stop(self) -> None:
        """Ask ``wait()`` to return (safe from a signal handler); call ``stop()`` afterwards."""
        self._stop.set()

    def wait(self) -> None:
        """Block until ``request_stop()`` or ``stop()`` is called from another thread or a signal handler."""
        while not self._stop.wait(0.5):
            pass

    @property
    def hold_target(self) -> np.ndarray | None:
        """The command the robot holds when nothing is buffered (None until the robot's state was read)."""
        return None if self._command is None else self._command.copy()

    # ---- link callbacks (link thread) ------------------------------------------------------------------------

    def _on_connection(self, up: bool) -> None:
        if up:  # lockstep: a new stream gets the current tick's observation again
            self._frame_due = True
            self.gate.wake()
        else:
            self.buffer.clear()  # link lost: hold, never run on a plan nobody supervises
            if not self._stop.is_set():
                log.warning("link lost: holding position")
        self._note_link("up" if up else "lost")

    def _note_link(self, kind: str, epoch: int = 0) -> None:
        """Record a command or a link change, after it took effect on the buffer."""
        record = LinkRecord(time.monotonic(), kind, epoch)
        self.links.append(record)
        self.log.note(record)

    def _on_message(self, down: agent_pb2.AgentDown) -> None:
        kind = down.WhichOneof("msg")
        if kind == "chunk":
            self._on_chunk(down.chunk)
        elif kind == "flush":
            self.buffer.flush(down.flush.epoch)
            self._note_link("flush", down.flush.epoch)
        elif kind == "step":
            self.gate.grant(down.step.tick)
        elif kind == "reset":
            epoch = down.reset.epoch
            self.buffer.flush(epoch)
            self._note_link("reset", epoch)
            self._robot_commands.put(lambda: self._reset_to_home(epoch))
            self.gate.wake()
        elif kind == "start":
            self.buffer.clear()
            self._note_link("start")
            scenario, seed = down.start.scenario, down.start.seed
            self._robot_commands.put(lambda: self._start_episode(scenario, seed))
            self.gate.wake()
        elif kind == "stop":
            self.buffer.clear()
            self._note_link("stop")
            log.info("stop from orchestrator (%s): holding", down.stop.reason)

    def _on_chunk(self, chunk) -> None:
        with self._seq_lock:
            at_capture = self._exec_at_seq.get(chunk.observation_seq)
            skip = self._executed_total - at_capture if at_capture is not None else 0
        try:
            admission = self.guard.admit(chunk, skip)
        except ActionRejected as e:  # the guard cleared the buffer: the robot holds
            self.rejected += 1
            log.warning("rejected chunk of epoch %d: %s", chunk.epoch, e)
            self.link.send_report(Report(kind=Report.ACTION_REJECTED, detail=str(e), epoch=chunk.epoch))
            return
        record = ChunkRecord(time.monotonic(), int(chunk.epoch), int(chunk.observation_seq), skip,
                             admission.accepted, admission.reason)
        self.chunks.append(record)
        self.log.note(record)
        if not admission.accepted:
            self.chunks_refused += 1
            log.info("chunk of epoch %d refused: %s", chunk.epoch, admission.reason)

    # ---- commands (run on the execute loop's thread, between ticks) ------------------------------------------

    def _reset_to_home(self, epoch: int) -> None:
        self._frame_due = True  # lockstep: the orchestrator waits for the robot's state after it, failed or not
        try:
            self.robot.reset_to_home()
        except Exception as e:  # the robot stays where it is and holds; the orchestrator decides what next
            log.exception("reset to home failed")
            self.link.send_report(Report(kind=Report.COMMAND_FAILED, detail=f"reset to home: {e}", epoch=epoch))
            return
        self._command = self.safety.clip_to_limits(self.robot.spec.home)
        self._adopt, self._state_wanted_after = None, None
        self.link.send_report(Report(kind=Report.RESET_DONE, epoch=epoch))

    def _start_episode(self, scenario: str, seed: int) -> None:
        release_free_memory()  # the frames of the last episode (trisystem.memory); the robot is re-laid-out anyway
        try:
            self.robot.start_episode(scenario, seed)
        except Exception as e:
            log.warning("cannot start episode %r seed %d: %s", scenario, seed, e)
            self.link.send_report(Report(kind=Report.COMMAND_FAILED,
                                         detail=f"start episode {scenario!r} seed {seed}: {e}"))
            return
        self.buffer.clear()  # chunks that raced the layout belong to the previous episode
        self._command = None  # the new layout's pose comes with the next observation
        self._state_wanted_after = time.monotonic()
        self._last_epoch = self.buffer.floor_epoch
        self.gate.restart()
        self._frame_due = True
        self.link.send_report(Report(kind=Report.EPISODE_STARTED, detail=f"{scenario} seed {seed}"))

    # ---- execute loop ----------------------------------------------------------------------------------------

    def _execute_loop(self) -> None:
        if self.config.realtime_priority is not None:
            _set_thread_priority(realtime=self.config.realtime_priority)
        period = self.period
        deadline = time.monotonic()
        last_wake: float | None = None
        next_stats = deadline + self.config.stats_every_s
        tick = 0
        while not self._stop.is_set():
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            wake = time.monotonic()
            ran_command = self._run_commands()
            if ran_command:  # a reset or a new layout took its time: restart the schedule, skip this period
                deadline = time.monotonic()
                last_wake = None
                continue
            held = self._tick(tick, wake)
            self._tick_done.set()
            tick += 1
            done = time.monotonic()
            deadline += period
            overrun = done > deadline
            if overrun and done > deadline + period:
                deadline = done  # absolute schedule, but never a burst of catch-up ticks after a long stall
            self.stats.record(None if last_wake is None else wake - last_wake, overrun=overrun, held=held)
            last_wake = wake
            if wake >= next_stats:
                next_stats = wake + self.config.stats_every_s
                self.link.send_report(Report(kind=Report.CONTROL_STATS, epoch=self._last_epoch,
                                             control=self.stats.drain()))

    def _lockstep_loop(self) -> None:
        """The simulated clock's loop: observe tick t once, wait for its Step, execute it; commands in between."""
        tick = 0
        while not self._stop.is_set():
            if self._run_commands():
                continue
            if self._frame_due:
                if not self.link.wait_connected(0.2):
                    continue
                self._frame_due = False
                self._capture_once()
            if self.gate.wait(0.2):
                self._tick(tick, time.monotonic())
                tick += 1
                self.gate.advance()
                self._frame_due = True

    def _run_commands(self) -> bool:
        ran = False
        while True:
            try:
                command = self._robot_commands.get_nowait()
            except queue.Empty:
                return ran
            ran = True
            try:
                command()
            except Exception:  # a failing robot command must not kill the control loop
                log.exception("robot command failed")

    def _tick(self, tick: int, wake: float) -> bool:
        """Execute one action or hold; returns whether it held."""
        if self._command is None:
            adopt = self._adopt
            if adopt is None:
                return True  # the robot's state is not known yet: command nothing
            self._command, self._adopt, self._state_wanted_after = adopt, None, None
        try:
            step = self.guard.next_command(self._command)
        except ActionRejected as e:  # the chunk was validated on arrival; this guards against robot-side changes
            self.rejected += 1
            self.link.send_report(Report(kind=Report.ACTION_REJECTED, detail=str(e), epoch=self._last_epoch))
            self._apply(self._command)
            self._hold_began(tick, wake)
            return True
        if step is None:
            self._apply(self._command)
            if self._was_executing:
                self._hold_began(tick, wake)
                self.link.send_report(Report(kind=Report.BUFFER_EMPTY, epoch=self._last_epoch))
            self.log.append(TickRecord(tick, wake, True, self._last_epoch, -1, -1, tuple(map(float, self._command)),
                                       False))
            return True
        item, clamped = step
        self._command = clamped.command
        self._apply(self._command)
        self._last_epoch = item.epoch
        self._last_tick = tick
        self._was_executing = True
        with self._seq_lock:
            self._executed_total += 1
        self.log.append(TickRecord(tick, wake, False, item.epoch, item.observation_seq, item.index,
                                   tuple(map(float, self._command)), clamped.limited))
        return False

    def _hold_began(self, tick: int, wake: float) -> None:
        """Tick ``tick`` (started at ``wake``) is the first to hold since an action ran: record when and why the
        buffer ran dry, and how long before this tick that was."""
        if not self._was_executing:
            return
        self._was_executing = False
        dry = self.buffer.dry
        if dry is None:  # a chunk arrived since this tick found the buffer empty: the hold lasts this tick only
            return
        record = HoldRecord(dry.time, dry.cause, self._last_tick, tick, wake, self._last_epoch)
        self.holds.append(record)
        self.log.note(record)
        self.metrics.holds[dry.cause].inc()
        self.metrics.hold_delay.observe(record.delay)

    def _apply(self, command: np.ndarray) -> None:
        try:
            self.robot.apply_action(command)
        except ValueError:
            log.exception("robot refused command %s", command)

    # ---- capture ---------------------------------------------------------------------------------------------

    def _capture_loop(self) -> None:
        if self.config.capture_nice:
            _set_thread_priority(nice=self.config.capture_nice)
        period = 1.0 / self.config.capture_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            if not self.link.connected:
                self.link.wait_connected(0.2)
                deadline = time.monotonic()
                continue
            # latest-only: capture again only once the previous observation is on its way
            if not self.link.wait_mailbox_empty(0.2):
                continue
            delay = deadline - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            # Capture right after an actuation: the frame shows the newest command's effect, and a robot that
            # serialises reads with actuation (the twin) is read in the gap between two ticks.
            self._tick_done.clear()
            self._tick_done.wait(2 * self.period)
            deadline = max(deadline + period, time.monotonic())
            self._capture_once()

    def _capture_once(self) -> None:
        t = time.monotonic()
        # Read the executed count before observing: a robot that blocks actuation while it reads (the twin renders
        # under its lock) releases queued ticks right after, and those come after this observation.
        executed = self._executed_total
        obs = self.robot.observe()
        wanted = self._state_wanted_after
        if wanted is not None and t > wanted:
            self._adopt = self.safety.clip_to_limits(obs.state)
        with self._seq_lock:
            self._seq += 1
            seq = self._seq
            self._exec_at_seq[seq] = executed
            while len(self._exec_at_seq) > 256:
                self._exec_at_seq.popitem(last=False)
        up = agent_pb2.AgentUp()
        codec.observation_to_proto(obs, robot_id=self.config.robot_id, seq=seq, capture_time=t,
                                   actions_buffered=len(self.buffer), epoch_executing=self._last_epoch,
                                   tick=self.gate.tick if self.config.lockstep else 0,
                                   jpeg_quality=self.config.jpeg_quality, out=up.observation)
        self.link.offer_observation(up)


def _set_thread_priority(*, realtime: int | None = None, nice: int | None = None) -> None:
    """Best effort, for the calling thread: SCHED_FIFO at ``realtime`` (needs CAP_SYS_NICE), or a ``nice`` value
    (raising it needs no privilege). Where the OS refuses, the thread keeps its default scheduling."""
    tid = threading.get_native_id()
    try:
        if realtime is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime))  # 0: the calling thread
        elif nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError) as e:
        log.info("thread %d keeps its default scheduling: %s", tid, e)
