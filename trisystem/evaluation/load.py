"""``trisystem eval load``: how many robots one stack holds at 20 Hz on this machine, and what breaks first.

For 1, 2, ... robots, ``trisystem up --robots N`` on free loopback ports (its own backends unless named: the learned
Critic when committed, so the Critic reads frames the twins render), every robot running Tri-System episodes back
to back on the wall clock. After every robot moved and a warm-up, a window of ``seconds`` is measured:

- per robot, from the agent's own records (``robot_agent.records``): the control period error ``|T - 50 ms|``
  (p50, p99, max) and the held ticks;
- from the orchestrator's ``/metrics`` at both ends of the window: frames received, Critic verdicts, frames the
  Critic never judged because it was busy with an earlier one (``trisystem_critic_frames_skipped``), and the frame
  bytes on each link (received from the robots, sent to each model server);
- from ``/proc``: each process's CPU over the window, so the orchestrator's CPU per robot-frame and which process
  ran out of core first.

A step **holds** when every robot's period error p99 is within 5 ms and the Critic skipped no frame. The steps go up
until one does not hold (that step says what broke) or ``max_robots``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from trisystem.evaluation.agent_records import AgentRecords, quantiles
from trisystem.evaluation.proc_stats import sample
from trisystem.evaluation.up_process import (
    UpProcess,
    add_backend_arguments,
    backend_flags,
    emit_figures,
    harness_home,
    start_up,
)
from trisystem.launcher import StackConfig, StackError, http_json
from trisystem.run import start_task

PERIOD_S = 0.05
PERIOD_ERROR_P99_MS = 5.0
COUNTERS = ("trisystem_observations", "trisystem_critic_evaluations", "trisystem_critic_frames_skipped",
            "trisystem_frame_bytes", "trisystem_brain_calls")


@dataclass(frozen=True)
class LoadConfig:
    """The steps and their window. Seconds unless named otherwise."""

    home: Path
    max_robots: int = 4
    seconds: float = 30.0  # the measured window of each step
    warmup_s: float = 5.0  # after every robot moved
    scenario: str = "fallen"  # the longest episodes: the fewest restarts in a window
    seed: int = 4000
    backends: tuple[str, ...] = ()  # ``trisystem up`` flags; () its defaults
    time_limit_s: float = 180.0
    ready_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if self.max_robots < 1 or self.seconds <= 0 or self.warmup_s < 0:
            raise ValueError(f"need max_robots >= 1, seconds > 0, warmup_s >= 0; got {self}")


@dataclass(frozen=True)
class _Snapshot:
    time: float
    counters: dict[tuple[str, tuple[tuple[str, str], ...]], float]
    cpu_s: dict[str, float]


def _counters(url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    with urllib.request.urlopen(f"{url}/metrics", timeout=5.0) as reply:
        text = reply.read().decode()
    out: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
    for family in text_string_to_metric_families(text):
        if family.name not in COUNTERS:
            continue
        for s in family.samples:
            if s.name.endswith("_total"):
                out[(family.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _snapshot(stack: StackConfig, up: UpProcess) -> _Snapshot:
    cpu: dict[str, float] = {}
    for name, pid in up.processes().items():
        try:
            cpu[name] = sample(pid).cpu_s
        except ProcessLookupError:
            continue
    return _Snapshot(time.monotonic(), _counters(stack.http_url), cpu)


def _delta(a: _Snapshot, b: _Snapshot, name: str, **labels: str) -> float:
    """The growth of counter ``name`` over the window, summed over the series matching ``labels``."""
    total = 0.0
    for (family, series), value in b.counters.items():
        d = dict(series)
        if family == name and all(d.get(k) == v for k, v in labels.items()):
            total += value - a.counters.get((family, series), 0.0)
    return total


class _Episodes:
    """Keeps every robot in an episode: a robot whose task ended gets the next seed's at once."""

    def __init__(self, config: LoadConfig, stack: StackConfig, token: str) -> None:
        self.config, self.stack, self.token = config, stack, token
        self.next_seed = config.seed
        self.tasks = {rid: self._start(rid) for rid in stack.robot_ids()}
        self.ended: list[dict[str, Any]] = []

    def _start(self, robot: str) -> str:
        self.next_seed += 1
        return start_task(self.stack, self.token, scenario=self.config.scenario, mode="tri", seed=self.next_seed,
                          time_limit_s=self.config.time_limit_s, robot=robot)

    def poll(self) -> None:
        for robot, task_id in self.tasks.items():
            status, task = http_json("GET", f"{self.stack.http_url}/api/tasks/{task_id}", timeout=2.0)
            if status == 200 and task.get("done"):
                self.ended.append({"robot": robot, "state": task["state"], "time": time.monotonic()})
                self.tasks[robot] = self._start(robot)

    def stop(self) -> None:
        for task_id in self.tasks.values():
            http_json("POST", f"{self.stack.http_url}/api/tasks/{task_id}/stop", token=self.token, timeout=5.0)


def _robot_figures(records: AgentRecords, a: float, b: float) -> dict[str, Any]:
    ticks = [r for r in records.ticks if a <= r.time <= b]
    periods = [t1.time - t0.time for t0, t1 in zip(ticks, ticks[1:], strict=False)]
    return {"ticks": len(ticks), "held_ticks": sum(r.held for r in ticks),
            "period_error_ms": quantiles([abs(p - PERIOD_S) for p in periods], 1000.0, 2),
            "overruns": sum(p > 2 * PERIOD_S for p in periods)}


def _step(config: LoadConfig, n: int) -> dict[str, Any]:
    home = config.home / f"robots-{n}"
    up, stack, token = start_up(home, list(config.backends), robots=n, agent_log=home / "agent.jsonl",
                                ready_timeout_s=config.ready_timeout_s)
    episodes: _Episodes | None = None
    try:
        records = {rid: AgentRecords(stack.agent_log_of(rid) or home / "agent.jsonl") for rid in stack.robot_ids()}
        episodes = _Episodes(config, stack, token)
        deadline = time.monotonic() + 120.0
        for rid, rec in records.items():
            while not any(not r.held for r in rec.ticks):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"robot {rid} executed no action within 120 s of its task's start")
                time.sleep(0.2)
                rec.poll()
        end = time.monotonic() + config.warmup_s
        while time.monotonic() < end:
            episodes.poll()
            time.sleep(0.5)
        a = _snapshot(stack, up)
        load_before = os.getloadavg()
        while time.monotonic() < a.time + config.seconds:
            episodes.poll()
            time.sleep(0.5)
        b = _snapshot(stack, up)
        episodes.stop()
    finally:
        left_behind = up.stop()
        (home / "up.log").write_text(up.output() + "\n")
    span = b.time - a.time
    robots: dict[str, Any] = {}
    for rid, rec in records.items():
        rec.poll()
        frames = _delta(a, b, "trisystem_observations", robot=rid)
        robots[rid] = {**_robot_figures(rec, a.time, b.time), "frames": int(frames),
                       "critic_verdicts": int(_delta(a, b, "trisystem_critic_evaluations", robot=rid)),
                       "critic_frames_skipped": int(_delta(a, b, "trisystem_critic_frames_skipped", robot=rid)),
                       "brain_calls": int(_delta(a, b, "trisystem_brain_calls", robot=rid))}
    frames = sum(r["frames"] for r in robots.values())
    ticks = sum(r["ticks"] for r in robots.values())
    worst = max(r["period_error_ms"].get("p99", 0.0) for r in robots.values())
    skipped = sum(r["critic_frames_skipped"] for r in robots.values())
    cpu = {name: round(100.0 * (b.cpu_s[name] - a.cpu_s.get(name, b.cpu_s[name])) / span, 1) for name in b.cpu_s}
    broke = []
    if worst > PERIOD_ERROR_P99_MS:
        broke.append(f"period error p99 {worst:.1f} ms > {PERIOD_ERROR_P99_MS:g} ms")
    if skipped:
        broke.append(f"the Critic skipped {skipped} frames")
    orchestrator_cpu = b.cpu_s.get("orchestrator", 0.0) - a.cpu_s.get("orchestrator", 0.0)
    return {
        "robots": n, "seconds": round(span, 1), "held": not broke, "broke": broke,
        "period_error_p99_ms_worst": worst, "critic_frames_skipped": skipped,
        "orchestrator_cpu_ms_per_frame": round(1000.0 * orchestrator_cpu / frames, 3) if frames else None,
        "frame_bytes_per_tick": {link: round(_delta(a, b, "trisystem_frame_bytes", link=link) / ticks)
                                 for link in ("agent", "brain", "cerebellum", "critic")} if ticks else {},
        "cpu_percent": cpu, "load_average": [round(x, 2) for x in load_before],
        "episodes_ended": len(episodes.ended) if episodes else 0, "per_robot": robots, "left_behind": left_behind,
    }


def run_load(config: LoadConfig) -> dict[str, Any]:
    """The steps of ``config`` (module doc): each step's figures, the most robots held, what broke beyond."""
    steps: list[dict[str, Any]] = []
    error = None
    t0 = time.monotonic()
    for n in range(1, config.max_robots + 1):
        print(f"load: {n} robot(s) ...", file=sys.stderr, flush=True)
        try:
            step = _step(config, n)
        except (TimeoutError, StackError) as e:
            error = f"{n} robots: {e}"
            break
        steps.append(step)
        print(f"load: {n} robot(s): period error p99 worst {step['period_error_p99_ms_worst']} ms, Critic skipped "
              f"{step['critic_frames_skipped']} frames, orchestrator {step['orchestrator_cpu_ms_per_frame']} ms CPU "
              f"per frame; {'held' if step['held'] else 'broke: ' + '; '.join(step['broke'])}",
              file=sys.stderr, flush=True)
        if not step["held"]:
            break
    held = [s["robots"] for s in steps if s["held"]]
    first_broken = next((s for s in steps if not s["held"]), None)
    return {"clock": "wall", "scenario": config.scenario, "window_s": config.seconds,
            "most_robots_held": max(held) if held else 0,
            "beyond": {"robots": first_broken["robots"], "broke": first_broken["broke"]} if first_broken else None,
            "steps": steps, "seconds": round(time.monotonic() - t0, 1), "error": error}


def _load(args: argparse.Namespace) -> int:
    home = harness_home(args, "load")
    backends = backend_flags(args)
    config = LoadConfig(home=home, max_robots=args.max_robots, seconds=args.seconds, scenario=args.scenario,
                        backends=backends)
    print(f"trisystem eval load: up to {config.max_robots} robots on one stack; logs and runs in {home}",
          file=sys.stderr, flush=True)
    figures = run_load(config)
    emit_figures(figures, args.json)
    return 0 if figures["error"] is None else 1


def register_load(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``eval load`` command."""
    s = sub.add_parser("load", help="1, 2, ... robots on one `trisystem up` at 20 Hz: period error, Critic frames "
                       "skipped, CPU per frame, frame bytes; the most robots held (JSON)")
    s.add_argument("--max-robots", type=int, default=4)
    s.add_argument("--seconds", type=float, default=30.0, help="measured window of each step")
    s.add_argument("--scenario", default="fallen")
    add_backend_arguments(s)
    s.add_argument("--home", default=None, help="where the stacks' logs and runs go (default: a new temporary "
                   "directory)")
    s.add_argument("--json", type=Path, default=None, help="also write the figures here")
    s.set_defaults(func=_load)
