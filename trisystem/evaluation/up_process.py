"""``trisystem up`` as a child process of a harness (``trisystem eval chaos``): what it printed, when each line was
read, the pid of each of its children as its supervisor restarts them, and a stop that leaves nothing behind.

The lines are read on a thread and stamped with ``time.monotonic()`` on arrival, the clock the agent's records use
(``robot_agent.records``), so "the supervisor restarted X" lines up with the robot's ticks. ``up`` dies with the
thread that started it (``die_with_parent``), and its children die with it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trisystem.launcher import StackConfig, die_with_parent, free_ports

_SPAWNED = re.compile(r"^trisystem:\s+(\S+)\s+pid (\d+)")
_RESTARTED = re.compile(r"^trisystem: (\S+) restarted \(restart (\d+), pid (\d+)\)")


@dataclass(frozen=True)
class Line:
    """One line ``up`` printed and the monotonic second it was read."""

    time: float
    text: str


class UpProcess:
    """A running ``trisystem up``; ``stop()`` (also on failure) ends it and whatever it left."""

    def __init__(self, args: list[str], env: dict[str, str], cwd: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "trisystem.cli", "up", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, env=env,
                                     cwd=cwd, preexec_fn=die_with_parent())
        self._lock = threading.Condition()
        self.lines: list[Line] = []
        self.pids: dict[str, int] = {}  # child name -> its current pid
        self._every_pid: set[int] = set()
        self._pump = threading.Thread(target=self._read, name="up-stdout", daemon=True)
        self._pump.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for text in self.proc.stdout:
            line = Line(time.monotonic(), text.rstrip("\n"))
            with self._lock:
                if m := _SPAWNED.match(line.text):
                    self.pids[m.group(1)] = int(m.group(2))
                elif m := _RESTARTED.match(line.text):
                    self.pids[m.group(1)] = int(m.group(3))
                self._every_pid.update(self.pids.values())
                self.lines.append(line)
                self._lock.notify_all()
        with self._lock:
            self._lock.notify_all()

    def wait_line(self, pattern: str, *, after: float, timeout: float) -> Line:
        """The first line read after monotonic second ``after`` that matches ``pattern`` (a regex);
        ``TimeoutError`` after ``timeout`` seconds or when ``up`` exits first."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                for line in self.lines:
                    if line.time > after and regex.search(line.text):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    tail = "\n".join(x.text for x in self.lines[-20:])
                    why = "exited" if self.proc.poll() is not None else f"printed nothing like it in {timeout:.0f} s"
                    raise TimeoutError(f"trisystem up {why} (waiting for /{pattern}/); its last lines:\n{tail}")
                self._lock.wait(min(left, 0.5))

    def pid(self, name: str) -> int:
        """The current pid of child ``name`` as ``up`` last reported it."""
        with self._lock:
            return self.pids[name]

    def processes(self) -> dict[str, int]:
        """``up`` itself and each child it reported: name -> current pid."""
        with self._lock:
            return {"up": self.proc.pid, **self.pids}

    def kill(self, name: str) -> float:
        """SIGKILL child ``name``; the monotonic second it was sent."""
        pid = self.pid(name)
        os.kill(pid, signal.SIGKILL)
        return time.monotonic()

    def output(self) -> str:
        """Everything read so far."""
        with self._lock:
            return "\n".join(line.text for line in self.lines)

    def stop(self, timeout: float = 20.0) -> list[int]:
        """SIGTERM ``up`` (SIGKILL after ``timeout``), then SIGKILL any child of it still running; returns the pids
        it left behind (none, if its stop and ``PR_SET_PDEATHSIG`` work)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._pump.join(5)
        with self._lock:
            pids = sorted(self._every_pid)
        left = [pid for pid in pids if _running_trisystem(pid)]
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        return left


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--brain``, ``--cerebellum``, ``--critic``: the backends a harness asks ``trisystem up`` for."""
    for service in ("brain", "cerebellum", "critic"):
        parser.add_argument(f"--{service}", default=None, help=f"{service} backend (default: `trisystem up`'s)")


def backend_flags(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``trisystem up`` flags of the backends ``add_backend_arguments`` parsed (none named: none)."""
    return tuple(arg for service in ("brain", "cerebellum", "critic") if getattr(args, service)
                 for arg in (f"--{service}-backend", getattr(args, service)))


def harness_home(args: argparse.Namespace, name: str) -> Path:
    """``--home``, or a new temporary directory for harness ``name``."""
    return Path(args.home) if args.home else Path(tempfile.mkdtemp(prefix=f"trisystem-{name}-"))


def emit_figures(figures: dict[str, Any], path: Path | None, *, not_printed: tuple[str, ...] = ()) -> None:
    """Print a harness's figures as JSON (less the keys ``not_printed``: per-episode rows), and write all of them
    to ``path`` too when given."""
    print(json.dumps({k: v for k, v in figures.items() if k not in not_printed}, indent=2))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2) + "\n")


def start_up(home: Path, backends: list[str], *, robots: int = 1, agent_log: Path | None = None,
             ready_timeout_s: float = 180.0) -> tuple[UpProcess, StackConfig, str]:
    """``trisystem up`` with ``backends`` (its ``--*-backend`` flags) and ``robots`` twin agents on free loopback
    ports, its runs under ``home``; returns once it announced its panel: the process, its ports and robot ids
    (``StackConfig``) and the control token. ``TimeoutError`` if it is not ready in ``ready_timeout_s``."""
    home.mkdir(parents=True, exist_ok=True)
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    stack = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                        critic_port=critic, home=home, robots=robots, agent_log=agent_log)
    token = secrets.token_urlsafe(24)
    args = [*backends, "--brain-port", str(brain), "--cerebellum-port", str(cerebellum), "--critic-port",
            str(critic), "--http-port", str(http), "--link-port", str(link), "--robots", str(robots)]
    if agent_log is not None:
        args += ["--agent-log", str(agent_log)]
    up = UpProcess(args, dict(os.environ, TRISYSTEM_HOME=str(home), TRISYSTEM_TOKEN=token), home)
    try:
        up.wait_line(r"control panel", after=0.0, timeout=ready_timeout_s)
    except TimeoutError:
        up.stop()
        raise
    return up, stack, token


def _running_trisystem(pid: int) -> bool:
    """Whether ``pid`` runs a ``trisystem`` command (a zombie runs nothing and holds no port; a pid the system gave
    to another program since is left alone)."""
    proc = Path(f"/proc/{pid}")
    try:
        state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        command = (proc / "cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z" and b"trisystem.cli" in command
