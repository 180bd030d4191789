"""``trisystem up`` and ``trisystem run``: the local stack's commands, and one episode through a running stack's
REST API (``start_task``, ``wait_task``, ``run_episode``), which the benchmarks and the evaluation reuse.

``trisystem up`` starts the stack (``trisystem.launcher.Stack``), waits until it is ready, then keeps it running
and restarts a child that exits (``trisystem.supervisor``) until Ctrl-C or SIGTERM, in start-up or later, and
stops it; killed outright, it takes its children with it (``trisystem.launcher.die_with_parent``).

``trisystem run --scenario fallen --mode tri --seed 0`` uses a running stack, or brings one up itself and shuts
down what it started; it starts one task through the REST API (``POST
/api/tasks`` with the bearer token), waits for the episode's end, writes the timeline PNG next to the
orchestrator's trace, summary and head-camera video in ``runs/<id>/``, and prints the outcome and the folder.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trisystem import defaults
from trisystem.launcher import (
    Stack,
    StackConfig,
    StackError,
    control_token,
    http_json,
    orchestrator_up,
    robot_connected,
)


@dataclass(frozen=True)
class RunResult:
    """How one ``trisystem run`` episode ended."""

    task_id: str
    state: str
    run_dir: Path | None
    status: dict[str, Any]
    files: dict[str, Path]

    @property
    def succeeded(self) -> bool:
        return self.state == "succeeded"


def start_task(config: StackConfig, token: str, *, scenario: str, mode: str, seed: int,
               time_limit_s: float | None, robot: str | None = None) -> str:
    """``POST /api/tasks`` on ``robot`` (default ``config.robot_id``); the task id, or ``StackError`` with the API's
    answer."""
    body: dict[str, Any] = {"mode": mode, "robot": robot or config.robot_id, "scenario": scenario, "seed": seed}
    if time_limit_s is not None:
        body["time_limit_s"] = time_limit_s
    status, reply = http_json("POST", f"{config.http_url}/api/tasks", body, token=token)
    if status != 201:
        raise StackError(f"POST /api/tasks answered {status}: {reply}")
    return str(reply["id"])


def wait_task(config: StackConfig, task_id: str, *, poll_s: float = 0.5, timeout_s: float | None = None,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Poll ``GET /api/tasks/{id}`` until the task is done; its final status."""
    url = f"{config.http_url}/api/tasks/{task_id}"
    t0 = time.monotonic()
    last = None
    while True:
        status, task = http_json("GET", url)
        if status != 200:
            raise StackError(f"GET {url} answered {status}: {task}")
        line = (task["state"], task.get("current_subtask"))
        if progress and line != last:
            progress(f"[{time.monotonic() - t0:6.1f} s] {task['state']}: {task.get('current_subtask') or ''}")
            last = line
        if task.get("done"):
            return task
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            raise StackError(f"task {task_id} not done after {timeout_s:.0f} s (state {task['state']})")
        time.sleep(poll_s)


def run_episode(config: StackConfig, *, scenario: str, mode: str, seed: int, time_limit_s: float | None,
                progress: Callable[[str], None] | None = None) -> RunResult:
    """Run one episode on the stack at ``config`` (bringing it up if none answers) and write its report."""
    from orchestrator.report import make_report, report_files

    say = progress or (lambda s: None)
    token = control_token(config.home)
    stack: Stack | None = None
    try:
        if orchestrator_up(config):
            say(f"using the stack already running at {config.http_url}")
        else:
            stack = Stack(config, token)
            say(f"starting the local stack (logs in {stack.log_dir})")
            stack.start()
            took = stack.wait_ready(progress=say)
            say(f"stack ready in {took:.1f} s")
        _wait_robot(config, stack)
        task_id = start_task(config, token, scenario=scenario, mode=mode, seed=seed, time_limit_s=time_limit_s)
        say(f"task {task_id}: {mode} on {scenario} seed {seed}")
        try:
            status = wait_task(config, task_id, progress=say)
        except KeyboardInterrupt:
            http_json("POST", f"{config.http_url}/api/tasks/{task_id}/stop", token=token)
            raise
        run_dir = Path(status["run_dir"]) if status.get("run_dir") else None
        files: dict[str, Path] = {}
        if run_dir is not None:
            _wait_files(run_dir)
            files = report_files(run_dir)
            if "timeline" not in files:  # an orchestrator started without reports: draw it here
                files = make_report(run_dir)
        return RunResult(task_id, status["state"], run_dir, status, files)
    finally:
        if stack is not None:
            say("stopping the stack it started")
            stack.stop()


def _wait_robot(config: StackConfig, stack: Stack | None, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not robot_connected(config):
        if stack is not None:
            stack._check_alive(stack.child("agent"))
        if time.monotonic() > deadline:
            raise StackError(f"robot {config.robot_id} is not connected to {config.http_url} after {timeout:.0f} s")
        time.sleep(0.25)


def _wait_files(run_dir: Path, timeout: float = 30.0) -> None:
    """The orchestrator finishes the video and the timeline just before the task reads as done; on a busy
    machine the files can trail the state by a moment."""
    deadline = time.monotonic() + timeout
    while not all((run_dir / n).exists() for n in ("summary.json", "timeline.png")) and time.monotonic() < deadline:
        time.sleep(0.1)


# ---- CLI ----------------------------------------------------------------------------------------------------


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Fill the parser of ``trisystem up`` or ``trisystem run``."""
    parser.add_argument("--critic-backend", default=None,
                        help="Critic backend (default: florence2 on models/critic/tiny if present, else oracle)")
    parser.add_argument("--brain-backend", default=None,
                        help="Brain backend (default: florence2 on models/brain/tiny if present, else oracle)")
    parser.add_argument("--cerebellum-backend", default=None,
                        help="Cerebellum backend (default: flow on models/cerebellum/flow if present, else scripted)")
    parser.add_argument("--robot-id", default=defaults.ROBOT_ID)
    parser.add_argument("--http-port", type=int, default=defaults.HTTP_PORT,
                        help="orchestrator panel, REST API, /metrics")
    parser.add_argument("--link-port", type=int, default=defaults.LINK_PORT, help="orchestrator AgentLink gRPC")
    parser.add_argument("--brain-port", type=int, default=defaults.BRAIN_PORT,
                        help="(metrics on port + 1000, as for the others)")
    parser.add_argument("--cerebellum-port", type=int, default=defaults.CEREBELLUM_PORT)
    parser.add_argument("--critic-port", type=int, default=defaults.CRITIC_PORT)
    parser.add_argument("--tls-dir", type=Path, default=None,
                        help="mutual TLS on every gRPC link, with the certificates of this `trisystem certs` "
                        "directory (default: plaintext, for loopback only)")
    parser.add_argument("--agent-log", type=Path, default=None,
                        help="the agent writes every tick, chunk, flush, link change and hold here as JSON lines "
                        "(robot_agent.records; `trisystem eval chaos` reads it)")
    if name == "up":
        parser.add_argument("--robots", type=int, default=1,
                            help="twin agents on the one orchestrator (default %(default)s); with several, their ids "
                            "are <robot-id>-0, -1, ... and each writes its own --agent-log (<name>-<id>.jsonl)")
        parser.set_defaults(func=_up)
        return
    parser.add_argument("--scenario", default="fallen", help="twin scenario: ordered, scattered, left_cup, fallen")
    parser.add_argument("--mode", default="tri", choices=("tri", "dual", "single"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-limit", type=float, default=None, help="episode time limit in seconds")
    parser.add_argument("--json", type=Path, default=None, help="also write the final task status here")
    parser.set_defaults(func=_run)


def _config(args: argparse.Namespace) -> StackConfig:
    return StackConfig(http_port=args.http_port, link_port=args.link_port, brain_port=args.brain_port,
                       cerebellum_port=args.cerebellum_port, critic_port=args.critic_port,
                       brain_backend=args.brain_backend,
                       cerebellum_backend=args.cerebellum_backend, critic_backend=args.critic_backend,
                       robot_id=args.robot_id, tls_dir=args.tls_dir, agent_log=args.agent_log,
                       robots=getattr(args, "robots", 1))


def _say(line: str) -> None:
    print(f"trisystem: {line}", flush=True)


class _Stopped(Exception):
    """SIGTERM or SIGINT reached ``trisystem up``, in start-up or while it serves."""


@dataclass
class _StopSignal:
    """How ``trisystem up`` takes SIGTERM and SIGINT.

    In start-up the handler raises, so that start-up ends at once, not once every child is ready. Once the stack
    serves, it only records the signal and the main loop stops between two polls: raised inside ``Popen.poll()``,
    the exception can land after ``poll`` took its lock and before the ``try`` that releases it, and the child could
    then never be reaped (reproduced on Python 3.11). Further signals are ignored so that none cuts the stop short
    (it is bounded: SIGKILL after a few seconds).
    """

    serving: bool = False
    received: str | None = None

    def __call__(self, signum: int, frame: object) -> None:
        _ignore_stop_signals()
        name = signal.Signals(signum).name
        if not self.serving:
            raise _Stopped(name)
        self.received = name


def _ignore_stop_signals() -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)


def _up(args: argparse.Namespace) -> int:
    from trisystem.supervisor import Supervisor

    config = _config(args)
    if orchestrator_up(config):
        print(f"trisystem up: an orchestrator already answers at {config.http_url}", file=sys.stderr)
        return 1
    stack = Stack(config, control_token(config.home))
    supervisor: Supervisor | None = None
    stop = _StopSignal()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        stack.start()
        for ch in stack.children:
            _say(f"  {ch.name:<12} pid {ch.process.pid:<7} log {ch.log}")
        took = stack.wait_ready(progress=_say)
        _say(f"all {len(stack.children)} processes ready in {took:.1f} s (brain: {config.brain()[0]}, cerebellum: "
             f"{config.cerebellum()[0]}, critic: {config.critic()[0]})")
        links = "plaintext (loopback only)" if config.tls_dir is None else f"mutual TLS ({config.tls_dir})"
        _say(f"gRPC links: {links}")
        supervisor = Supervisor(stack, say=_say)  # before the panel is announced: a ready stack is supervised
        stop.serving = True
        _say(f"control panel {config.http_url}/  (Ctrl-C stops everything)")
        while stop.received is None:
            supervisor.poll()
            time.sleep(0.25)
        raise _Stopped(stop.received)
    except _Stopped as e:
        _say(f"{e}: stopping")
    except StackError as e:
        print(f"trisystem up: {e}", file=sys.stderr)
        return 1
    finally:
        _ignore_stop_signals()  # also after a StackError: no late signal cuts the stop short
        t0 = time.monotonic()
        stuck = stack.stop()
        restarts = f"; restarts: {supervisor.summary()}" if supervisor is not None else ""
        _say(f"stopped in {time.monotonic() - t0:.1f} s{restarts}")
        if stuck:
            _say(f"still there after SIGKILL: {', '.join(stuck)}")
    return 0


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM behaves like Ctrl-C, so the stack ``run`` started is always shut down."""
    raise KeyboardInterrupt


def _run(args: argparse.Namespace) -> int:
    config = _config(args)
    signal.signal(signal.SIGTERM, _interrupt)
    if not orchestrator_up(config):
        _say(f"backends: brain {config.brain()[0]}, cerebellum {config.cerebellum()[0]}, "
             f"critic {config.critic()[0]}")
    try:
        result = run_episode(config, scenario=args.scenario, mode=args.mode, seed=args.seed,
                             time_limit_s=args.time_limit, progress=_say)
    except StackError as e:
        print(f"trisystem run: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("trisystem run: interrupted", file=sys.stderr)
        return 130
    s = result.status
    _say(f"outcome: {result.state}" + (f" ({s['reason']})" if s.get("reason") else "")
         + (f", twin success: {s['twin_success']}" if s.get("twin_success") is not None else ""))
    _say(f"Brain calls {s.get('brain_calls')}, preemptions {s.get('preemptions')}")
    _say(f"run folder: {result.run_dir}")
    for name, path in sorted(result.files.items()):
        _say(f"  {name}: {path}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(s, indent=2) + "\n")
    return 0 if result.succeeded else 1
