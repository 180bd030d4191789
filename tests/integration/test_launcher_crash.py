"""``trisystem up`` stopped at any moment leaves no child behind, and supervises its children while it runs.

Real processes on free loopback ports: ``trisystem up`` with the oracle Brain and Critic and the scripted
Cerebellum, killed with SIGKILL once ready and in the middle of its start-up, stopped with SIGTERM in start-up and
once ready, and with SIGINT (Ctrl-C) in start-up and once ready. Faults of its children, counted over many kills,
are in ``test_chaos.py``.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from trisystem import defaults
from trisystem.launcher import free_ports, grpc_serving, port_free

GONE_WITHIN_S = 3.0


@dataclass
class Up:
    """One ``trisystem up`` process and the lines it printed."""

    proc: subprocess.Popen[str]
    ports: list[int]  # brain, cerebellum, critic, http, link
    lines: list[str] = field(default_factory=list)
    _queue: queue.Queue[str] = field(default_factory=queue.Queue)
    _pump: threading.Thread | None = None

    def pump(self) -> None:
        self._pump = threading.Thread(target=lambda: [self._queue.put(s) for s in self.proc.stdout], daemon=True)
        self._pump.start()

    def output(self) -> str:
        """Everything it printed, once it has exited."""
        assert self._pump is not None and self.proc.poll() is not None
        self._pump.join(5)
        while not self._queue.empty():
            self.lines.append(self._queue.get())
        return "".join(self.lines)

    def read_until(self, predicate: Callable[[str], bool], timeout: float, what: str) -> str:
        """The first line (from now on) that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while True:
            assert time.monotonic() < deadline, f"no line with {what} after {timeout:.0f} s:\n" + "".join(self.lines)
            try:
                line = self._queue.get(timeout=0.2)
            except queue.Empty:
                assert self.proc.poll() is None, f"up exited ({self.proc.returncode}):\n" + "".join(self.lines)
                continue
            self.lines.append(line)
            if predicate(line):
                return line

    def children(self) -> dict[str, int]:
        """Child name -> pid, from the lines printed right after the spawn."""
        self.read_until(lambda s: " agent " in s and "pid" in s, 60, "the agent's pid")
        spawned = (re.search(r"^trisystem:\s+(\w+)\s+pid (\d+)", s) for s in self.lines)
        return {m.group(1): int(m.group(2)) for m in spawned if m}

    def all_ports(self) -> list[int]:
        servers = self.ports[:3]
        return [*self.ports, *(p + defaults.METRICS_OFFSET for p in servers)]


def _alive(pid: int) -> bool:
    """Running (a zombie holds no port and runs nothing: it only waits to be reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _until(predicate: Callable[[], bool], timeout: float) -> float:
    """Seconds until ``predicate`` held; raises AssertionError after ``timeout``."""
    t0 = time.monotonic()
    while not predicate():
        assert time.monotonic() - t0 < timeout, f"not within {timeout} s"
        time.sleep(0.05)
    return time.monotonic() - t0


@contextlib.contextmanager
def trisystem_up(home: Path, ports: list[int] | None = None) -> Iterator[Up]:
    ports = ports or free_ports(5, with_metrics=3)
    brain, cerebellum, critic, http, link = ports
    env = dict(os.environ, TRISYSTEM_HOME=str(home), TRISYSTEM_TOKEN=secrets.token_urlsafe(24))
    argv = [sys.executable, "-m", "trisystem.cli", "up", "--critic-backend", "oracle", "--brain-port", str(brain),
            "--cerebellum-port", str(cerebellum), "--critic-port", str(critic), "--http-port", str(http),
            "--link-port", str(link)]
    up = Up(subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env), ports)
    up.pump()
    pids: list[int] = []
    try:
        yield up
    finally:
        if up.proc.poll() is None:
            up.proc.kill()
        up.proc.wait(10)
        pids = [int(m.group(1)) for s in up.lines if (m := re.search(r"pid (\d+)", s))]
        for pid in pids:  # what a failed test left behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _assert_all_gone(up: Up, pids: list[int]) -> float:
    took = _until(lambda: not [p for p in pids if _alive(p)], GONE_WITHIN_S)
    _until(lambda: all(port_free("127.0.0.1", p) for p in up.all_ports()), GONE_WITHIN_S)
    return took


@pytest.fixture(autouse=True)
def _twin() -> None:
    pytest.importorskip("robot_agent.twin.robot", reason="the twin robot is not built yet")


def test_sigkill_of_a_ready_up_takes_every_child_and_up_starts_again_at_once(tmp_path: Path) -> None:
    with trisystem_up(tmp_path) as up:
        pids = up.children()
        up.read_until(lambda s: "control panel" in s, 150, "control panel")
        # Supervision: a SIGKILLed model server is started again and serves within a few seconds.
        os.kill(pids["cerebellum"], signal.SIGKILL)
        t0 = time.monotonic()
        restarted = up.read_until(lambda s: "cerebellum restarted" in s, 10, "cerebellum restarted")
        new_pid = int(re.search(r"pid (\d+)", restarted).group(1))
        assert new_pid != pids["cerebellum"]
        _until(lambda: grpc_serving(f"127.0.0.1:{up.ports[1]}"), 15)
        assert time.monotonic() - t0 < 15
        assert any("cerebellum exited with code -9" in s for s in up.lines)
        up.proc.send_signal(signal.SIGKILL)
        _assert_all_gone(up, [*pids.values(), new_pid])
        ports = up.ports
    with trisystem_up(tmp_path, ports) as again:  # the same ports, at once
        pids = again.children()
        again.read_until(lambda s: "control panel" in s, 150, "control panel")
        again.proc.send_signal(signal.SIGTERM)
        assert again.proc.wait(20) == 0, again.output()
        _assert_all_gone(again, list(pids.values()))
        assert "restarts: none" in again.output()


@pytest.mark.parametrize("ready", [False, True], ids=["in-start-up", "ready"])
def test_sigint_stops_every_child_and_up_starts_again_at_once(tmp_path: Path, ready: bool) -> None:
    with trisystem_up(tmp_path) as up:
        pids = list(up.children().values())
        if ready:
            up.read_until(lambda s: "control panel" in s, 150, "control panel")
        else:
            time.sleep(0.5)
        up.proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert up.proc.wait(10) == 0
        _assert_all_gone(up, pids)
        assert "SIGINT: stopping" in up.output()
        ports = up.ports
    if ready:
        with trisystem_up(tmp_path, ports) as again:  # the same ports, at once
            again.read_until(lambda s: "control panel" in s, 150, "control panel")


def test_sigkill_in_start_up_leaves_no_child(tmp_path: Path) -> None:
    with trisystem_up(tmp_path) as up:
        pids = list(up.children().values())
        time.sleep(0.5)
        up.proc.send_signal(signal.SIGKILL)
        _assert_all_gone(up, pids)
        assert not any("ready" in s for s in up.lines)  # it was killed in start-up


def test_sigterm_in_start_up_stops_every_child_promptly(tmp_path: Path) -> None:
    with trisystem_up(tmp_path) as up:
        pids = list(up.children().values())
        time.sleep(0.5)
        t0 = time.monotonic()
        up.proc.send_signal(signal.SIGTERM)
        assert up.proc.wait(10) == 0
        assert time.monotonic() - t0 < 6.0
        _assert_all_gone(up, pids)
        out = up.output()
        assert "SIGTERM: stopping" in out and "processes ready in" not in out
