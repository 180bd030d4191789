"""``trisystem eval chaos``: faults, counted. Through ``trisystem up`` and its supervisor, SIGKILL each model server
(Brain, Cerebellum, Critic) ``kills`` times at random ticks of twin episodes, then the orchestrator
``orchestrator_kills`` times, and measure what the robot and the stack did.

The stack runs on free loopback ports with the fast backends (the oracle Brain and Critic, the scripted
Cerebellum) and the agent on the **wall clock**: a fault is about real time (a server down for seconds while the
robot's 20 Hz loop runs on), which the simulated clock would stop. Every time is ``time.monotonic()``, which the
agent's records, the orchestrator's trace (through its episode's start) and this harness share on one host.

The server kills come one at a time: each ``gap_ticks`` (drawn at random) after the robot moved again following the
previous one, in episodes started one after another (several kills share an episode). Each orchestrator kill comes
at a random tick of an episode of its own, which then reads ``interrupted``. A last episode runs with no fault.

Figures (``run_chaos`` returns them, the CLI prints them as JSON):

- per target: the kills, those the supervisor restarted, and the seconds from the kill to the supervisor's
  ``restarted`` line (its detection and backoff), from that line to the server's health SERVING (the orchestrator:
  ``/api/health``), to the **first good answer** (the orchestrator's trace ``resume`` of that service; for the
  orchestrator, the agent's link up), and to the robot's first action after it (``moving``). A kill is ``noticed``
  when a call to the server failed (the orchestrator: the agent lost its link); a Brain kill that came while no
  Brain call was due goes unnoticed, and has no first answer;
- the holds (``agent_records.hold_figures``, ``held_still``) and the stale-epoch check (``stale_actions``);
- every episode's outcome.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from trisystem.evaluation.agent_records import AgentRecords, held_still, hold_figures, quantiles, stale_actions
from trisystem.evaluation.up_process import UpProcess, emit_figures, harness_home, start_up
from trisystem.launcher import (
    StackConfig,
    StackError,
    grpc_serving,
    http_json,
    orchestrator_up,
    robot_connected,
)
from trisystem.run import start_task

SERVERS = ("brain", "cerebellum", "critic")
PERIOD_S = 0.05  # the twin's 20 Hz control period


@dataclass(frozen=True)
class ChaosConfig:
    """What to kill, how often, and the bounds of every wait. Seconds unless named otherwise."""

    home: Path
    kills: int = 10  # SIGKILLs of each model server
    orchestrator_kills: int = 5
    seed: int = 0
    scenario: str = "ordered"
    time_limit_s: float = 180.0  # per episode, wall clock
    gap_ticks: tuple[int, int] = (20, 120)  # a server kill comes this many ticks after the robot moved again
    orchestrator_ticks: tuple[int, int] = (20, 200)  # the episode tick of an orchestrator kill
    ready_timeout_s: float = 180.0  # ``trisystem up`` ready
    recover_timeout_s: float = 60.0  # a kill until the robot moves again
    max_s: float = 1800.0  # the whole run

    def __post_init__(self) -> None:
        if self.kills < 0 or self.orchestrator_kills < 0:
            raise ValueError("kills and orchestrator_kills must be >= 0")
        for lo, hi in (self.gap_ticks, self.orchestrator_ticks):
            if not 0 < lo <= hi:
                raise ValueError(f"tick ranges need 0 < low <= high, got {lo}..{hi}")


@dataclass
class Kill:
    """One SIGKILL and what followed it (monotonic seconds; None: did not happen)."""

    target: str
    task: str
    tick: int  # the episode's tick when it was sent
    killed_at: float
    noticed: bool = False  # the orchestrator's call to it failed (the orchestrator: the agent lost its link)
    restarted_at: float | None = None
    serving_at: float | None = None
    answered_at: float | None = None
    moving_at: float | None = None

    def seconds(self) -> dict[str, float | None]:
        """kill -> restart, and restart -> serving, first good answer, robot moving."""
        def since(t: float | None, t0: float | None) -> float | None:
            return None if t is None or t0 is None else round(t - t0, 3)
        return {"restart_s": since(self.restarted_at, self.killed_at),
                "serving_s": since(self.serving_at, self.restarted_at),
                "answer_s": since(self.answered_at, self.restarted_at),
                "moving_s": since(self.moving_at, self.restarted_at)}


@dataclass
class Episode:
    """One task run during the faults, and its outcome."""

    task: str
    started_at: float
    kills: list[str] = field(default_factory=list)
    state: str = ""
    reason: str = ""
    twin_success: bool | None = None
    run_dir: str = ""


class ChaosRun:
    """The harness: ``trisystem up``, the agent's records, the episodes and the kills."""

    def __init__(self, config: ChaosConfig) -> None:
        self.config = config
        self.rng = random.Random(config.seed)
        self.records = AgentRecords(config.home / "agent.jsonl")
        self.stack = StackConfig(home=config.home)  # its ports once ``trisystem up`` is started
        self.token = ""
        self.kills: list[Kill] = []
        self.episodes: list[Episode] = []
        self.deadline = time.monotonic() + config.max_s
        self.up: UpProcess | None = None
        self._asked = 0.0  # when a task's state was last asked

    # ---- the run ---------------------------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Bring up the stack, inject every fault, run the last clean episode; the figures."""
        t0 = time.monotonic()
        left_behind: list[int] = []
        error = None
        try:
            self._start_up()
            self._server_kills()
            for _ in range(self.config.orchestrator_kills):
                self._orchestrator_kill()
            self._episode_to_end(self._start_episode())
        except (TimeoutError, StackError) as e:  # the figures so far still come out, with what stopped the run
            error = str(e)
        finally:
            if self.up is not None:
                left_behind = self.up.stop()
                (self.config.home / "up.log").write_text(self.up.output() + "\n")
        self.records.poll()
        return {**self._figures(time.monotonic() - t0, left_behind), "error": error}

    def _start_up(self) -> None:
        self.up, self.stack, self.token = start_up(
            self.config.home, ["--brain-backend", "oracle", "--cerebellum-backend", "scripted", "--critic-backend",
                               "oracle"], agent_log=self.records.path, ready_timeout_s=self.config.ready_timeout_s)

    def _server_kills(self) -> None:
        """Every server kill, in rounds of the three in random order, episodes one after another."""
        plan: list[str] = []
        for _ in range(self.config.kills):
            round_ = list(SERVERS)
            self.rng.shuffle(round_)
            plan += round_
        episode: Episode | None = None
        while plan:
            if episode is None or self._done(episode):
                episode = self._start_episode()
                self._wait(partial(self._moving_since, episode.started_at), "the episode's first action")
            if not self._until_tick(episode, self._episode_tick(episode) + self.rng.randint(*self.config.gap_ticks)):
                continue  # the episode ended first: the kill goes to the next one
            self._kill(plan.pop(0), episode)
        if episode is not None:
            self._episode_to_end(episode)

    def _until_tick(self, episode: Episode, tick: int) -> bool:
        """Wait until the episode reaches ``tick``; False if it ended (or its time limit passed) first."""
        reached = self._wait(lambda: self._episode_tick(episode) >= tick or self._done(episode), f"tick {tick}",
                             self.config.time_limit_s)
        return reached and not self._done(episode)

    def _kill(self, target: str, episode: Episode) -> None:
        """SIGKILL ``target``; wait for its restart, its health, and the robot moving again (bounded)."""
        assert self.up is not None
        tick = self._episode_tick(episode)
        kill = Kill(target, episode.task, tick, self.up.kill(target))
        self.kills.append(kill)
        episode.kills.append(target)
        timeout = self.config.recover_timeout_s
        try:
            line = self.up.wait_line(rf"^trisystem: {target} restarted", after=kill.killed_at, timeout=timeout)
        except TimeoutError:
            return
        kill.restarted_at = line.time
        if self._wait(lambda: self._serving(target), f"{target} serving", timeout):
            kill.serving_at = time.monotonic()
        self._wait(lambda: self._moving_since(kill.restarted_at or 0.0) or self._done(episode),
                   "the robot moving again", timeout)

    def _orchestrator_kill(self) -> None:
        episode = self._start_episode()
        if not self._until_tick(episode, self.rng.randint(*self.config.orchestrator_ticks)):
            self._episode_to_end(episode)
            return
        self._kill_orchestrator(episode)

    def _kill_orchestrator(self, episode: Episode) -> None:
        assert self.up is not None
        kill = Kill("orchestrator", episode.task, self._episode_tick(episode), self.up.kill("orchestrator"))
        self.kills.append(kill)
        episode.kills.append("orchestrator")
        timeout = self.config.recover_timeout_s
        try:
            kill.restarted_at = self.up.wait_line(r"^trisystem: orchestrator restarted", after=kill.killed_at,
                                                  timeout=timeout).time
        except TimeoutError:
            return
        if self._wait(lambda: orchestrator_up(self.stack), "the orchestrator's /api/health", timeout):
            kill.serving_at = time.monotonic()
        self._wait(lambda: robot_connected(self.stack), "the robot connected again", timeout)
        up = self._polled().first_link("up", kill.restarted_at)
        kill.answered_at = up.time if up is not None else None
        self._episode_to_end(episode)  # the restarted orchestrator reads it: interrupted

    # ---- episodes --------------------------------------------------------------------------------------------

    def _start_episode(self) -> Episode:
        t = time.monotonic()
        task = start_task(self.stack, self.token, scenario=self.config.scenario, mode="tri",
                          seed=self.rng.randrange(10_000), time_limit_s=self.config.time_limit_s)
        if not self._wait(lambda: self._polled().first_link("start", t) is not None, "the agent's episode start"):
            raise TimeoutError(f"the agent did not start task {task}'s episode within 60 s")
        start = self.records.first_link("start", t)
        assert start is not None
        episode = Episode(task, start.time)
        self.episodes.append(episode)
        return episode

    def _status(self, episode: Episode) -> dict[str, Any] | None:
        status, task = http_json("GET", f"{self.stack.http_url}/api/tasks/{episode.task}", timeout=2.0)
        return task if status == 200 else None

    def _done(self, episode: Episode) -> bool:
        """Whether the episode's task is done (asked at most twice a second: the harness must not load the
        orchestrator it measures)."""
        if episode.state:
            return True
        if time.monotonic() - self._asked < 0.5:
            return False
        self._asked = time.monotonic()
        task = self._status(episode)
        if task is None or not task.get("done"):
            return False
        episode.state, episode.reason = task["state"], task.get("reason") or ""
        episode.twin_success, episode.run_dir = task.get("twin_success"), task.get("run_dir") or ""
        return True

    def _episode_to_end(self, episode: Episode) -> None:
        if not self._wait(lambda: self._done(episode), f"task {episode.task} done", self.config.time_limit_s + 60):
            episode.state = "not done"
        if episode.run_dir:  # summary.json comes last: the trace is complete
            self._wait(lambda: (Path(episode.run_dir) / "summary.json").exists() or episode.state == "interrupted",
                       "the run folder", 30)

    # ---- observations ----------------------------------------------------------------------------------------

    def _polled(self) -> AgentRecords:
        self.records.poll()
        return self.records

    def _episode_tick(self, episode: Episode) -> int:
        self.records.poll()
        return len(self.records.ticks_since(episode.started_at))

    def _moving_since(self, t: float) -> bool:
        self.records.poll()
        return any(not r.held for r in self.records.ticks_since(t))

    def _serving(self, target: str) -> bool:
        port = {"brain": self.stack.brain_port, "cerebellum": self.stack.cerebellum_port,
                "critic": self.stack.critic_port}[target]
        return grpc_serving(f"{self.stack.host}:{port}", timeout=0.5)

    def _wait(self, predicate: Any, what: str, timeout: float = 60.0, poll_s: float = 0.05) -> bool:
        """Poll ``predicate`` until it holds (True) or ``timeout`` passes (False); ``TimeoutError`` past the run's
        own bound."""
        end = min(time.monotonic() + timeout, self.deadline)
        while not predicate():
            if time.monotonic() >= end:
                if time.monotonic() >= self.deadline:
                    raise TimeoutError(f"the chaos run passed its bound of {self.config.max_s:g} s ({what})")
                return False
            time.sleep(poll_s)
        return True

    # ---- figures ---------------------------------------------------------------------------------------------

    def _first_answers(self) -> None:
        """Each server kill's first good answer: the ``resume`` of its service in the episode's trace, after the
        restart; and the robot's first action after that (or after the restart, when nothing was resumed)."""
        offset = time.time() - time.monotonic()
        traces: dict[str, list[dict[str, Any]]] = {}
        for ep in self.episodes:
            path = Path(ep.run_dir) / "trace.jsonl" if ep.run_dir else None
            if path is None or not path.exists():
                continue
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            start = next((r for r in rows if r.get("type") == "episode_start"), None)
            if start is not None:
                t0 = float(start["wall"]) - offset
                traces[ep.task] = [{**r, "mono": t0 + float(r.get("t", 0.0))} for r in rows]
        for kill in self.kills:
            if kill.target == "orchestrator":
                kill.noticed = self.records.first_link("lost", kill.killed_at) is not None
                if kill.answered_at is not None:
                    kill.moving_at = self._first_action_after(kill.answered_at)
                continue
            # Up to the next kill of the same server: a kill that no call noticed must not be credited with the
            # failure and the resume of a later one (the Brain, asked only on triggers, often misses a kill).
            until = min((k.killed_at for k in self.kills if k.target == kill.target and k.killed_at > kill.killed_at),
                        default=float("inf"))
            after = [r for r in traces.get(kill.task, []) if r.get("service") == kill.target
                     and kill.killed_at < r["mono"] < until]
            kill.noticed = any(r["type"] == "rpc_error" for r in after)
            resume = next((r for r in after if r["type"] == "resume"), None)
            if resume is not None and kill.restarted_at is not None:
                kill.answered_at = resume["mono"]
                kill.moving_at = self._first_action_after(max(kill.restarted_at, kill.answered_at))

    def _first_action_after(self, t: float) -> float | None:
        return next((r.time for r in self.records.ticks_since(t) if not r.held), None)

    def _figures(self, seconds: float, left_behind: list[int]) -> dict[str, Any]:
        self._first_answers()
        per_target: dict[str, Any] = {}
        for target in (*SERVERS, "orchestrator"):
            kills = [k for k in self.kills if k.target == target]
            times = [k.seconds() for k in kills]
            per_target[target] = {
                "kills": len(kills),
                "restarted": sum(k.restarted_at is not None for k in kills),
                "serving_again": sum(k.serving_at is not None for k in kills),
                "noticed": sum(k.noticed for k in kills),
                "answered": sum(k.answered_at is not None for k in kills),
                "moving_again": sum(k.moving_at is not None for k in kills),
                **{name: quantiles([t[name] for t in times if t[name] is not None])
                   for name in ("restart_s", "serving_s", "answer_s", "moving_s")},
            }
        outcomes: dict[str, int] = {}
        for ep in self.episodes:
            outcomes[ep.state or "unknown"] = outcomes.get(ep.state or "unknown", 0) + 1
        return {
            "clock": "wall",
            "backends": {"brain": "oracle", "cerebellum": "scripted", "critic": "oracle"},
            "seed": self.config.seed,
            "seconds": round(seconds, 1),
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "kills": per_target,
            "holds": {**hold_figures(self.records, PERIOD_S), **held_still(self.records)},
            "stale_epoch_actions": stale_actions(self.records),
            "episodes": {"n": len(self.episodes), "outcomes": outcomes,
                         "list": [{k: v for k, v in asdict(ep).items() if k != "started_at"}
                                  for ep in self.episodes]},
            "kill_list": [{"target": k.target, "task": k.task, "tick": k.tick, "noticed": k.noticed, **k.seconds()}
                          for k in self.kills],
            "left_behind": left_behind,
        }


def run_chaos(config: ChaosConfig) -> dict[str, Any]:
    """Run the faults of ``config`` through ``trisystem up``; the figures (module doc)."""
    return ChaosRun(config).run()


def _chaos(args: argparse.Namespace) -> int:
    home = harness_home(args, "chaos")
    config = ChaosConfig(home=home, kills=args.kills, orchestrator_kills=args.orchestrator_kills, seed=args.seed,
                         scenario=args.scenario, max_s=args.max_seconds)
    print(f"trisystem eval chaos: {config.kills} kills of each model server, {config.orchestrator_kills} of the "
          f"orchestrator; logs and runs in {home}", file=sys.stderr, flush=True)
    figures = run_chaos(config)
    emit_figures(figures, args.json)
    return 0


def register_chaos(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``eval chaos`` command."""
    c = sub.add_parser("chaos", help="SIGKILL each model server and the orchestrator at random ticks of twin "
                       "episodes through `trisystem up`; print the figures as JSON")
    c.add_argument("--kills", type=int, default=10, help="SIGKILLs of each model server (default %(default)s)")
    c.add_argument("--orchestrator-kills", type=int, default=5, help="SIGKILLs of the orchestrator (default "
                   "%(default)s)")
    c.add_argument("--seed", type=int, default=0, help="draws the kills' order, their ticks and the layouts")
    c.add_argument("--scenario", default="ordered")
    c.add_argument("--max-seconds", type=float, default=1800.0, help="bound of the whole run")
    c.add_argument("--home", default=None, help="where the stack's logs, the runs and the agent's records go "
                   "(default: a new temporary directory)")
    c.add_argument("--json", type=Path, default=None, help="also write the figures here")
    c.set_defaults(func=_chaos)
