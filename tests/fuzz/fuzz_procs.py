"""Real processes for the fuzz tests: a model server (``trisystem serve``) or an orchestrator, each in its own
process on free loopback ports so that its health and its resident memory are its own.

Every fuzz test runs ``FAST_CASES`` cases in the fast suite and ``SLOW_CASES`` under ``-m slow`` (the ``cases``
parameter); the hypothesis settings keep no example database (nothing is written into the checkout).
"""

from __future__ import annotations

import os
import secrets
import statistics
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import grpc
import pytest
from hypothesis import HealthCheck, settings
from prometheus_client.parser import text_string_to_metric_families

from trisystem import defaults
from trisystem.launcher import free_ports, grpc_serving, http_json

ROOT = Path(__file__).resolve().parents[2]
FAST_CASES = 100
SLOW_CASES = 1000
# The slow cases and their nine replays (``assert_no_leak``) take the flow Cerebellum ~6 min on two cores.
CASES = [pytest.param(FAST_CASES, id="fast"),
         pytest.param(SLOW_CASES, id="slow", marks=[pytest.mark.slow, pytest.mark.timeout(1200)])]
# What a process may gain between the measured replays of a fuzz test's cases (``assert_no_leak``), over the two
# replays between the halves at 1000 cases: the allocator's bytes in use, 4 KiB kept per request; Python's blocks,
# four kept per request (their floor swings by ~4500 with the garbage collector's timing: the scripted
# Cerebellum's read 327386, 322985, 325064, 327049); the resident set, a bound for what neither counter sees (a
# base request is ~450 KiB).
HEAP_GROWTH_LIMIT_KIB = 8 * 1024
PYTHON_BLOCKS_GROWTH_LIMIT = 8000
RSS_GROWTH_LIMIT_KIB = 64 * 1024
# glibc raises its mmap threshold after freeing a large buffer and then keeps later frees of that size resident;
# a fixed threshold makes RSS count what the server holds, not what glibc caches after a 12 MB frame.
ALLOCATOR_ENV = {"MALLOC_MMAP_THRESHOLD_": str(1 << 20)}
# Replays before the measured ones: the allocator reaching the working set of these cases.
WARMUP_REPLAYS = 5
MEASURED_REPLAYS = 4
# The heap figures are read every this many cases of a replay, and a replay's figure is their lowest: between
# garbage collections the bytes in use also hold cycles not yet freed (a rejected request's traceback and its frames)
# and swing by ~30 MiB; what is kept raises the floor.
MEMORY_EVERY = 100


@dataclass(frozen=True)
class Memory:
    """From a process's ``/metrics`` (``trisystem.memory.HeapCollector``): the bytes its allocator has handed out,
    KiB, and the blocks Python's allocator has."""

    heap_in_use_kib: float
    python_blocks: float


def assert_no_leak(name: str, memory: Callable[[], Memory], rss_kib: Callable[[], int],
                   replay: Callable[[Callable[[], None]], None]) -> None:
    """Replay the cases ``WARMUP_REPLAYS`` times, then ``MEASURED_REPLAYS`` times; from the lowest figure of the first
    half of the measured replays to the lowest of the later half, the allocator's bytes in use, Python's blocks (each
    the floor over a replay, ``MEMORY_EVERY``) and the median resident set over a replay must each grow less than its
    limit. ``replay`` runs the cases once and calls its argument after each case.

    Memory kept per request raises the floor of the bytes in use (or of Python's blocks) by the same step every
    replay. The resident set is a poor leak figure: it also holds memory freed but kept in the heaps. The flow
    Cerebellum's median RSS over a replay rose 508, 518, 526, 526, 555, 564 MiB in its first six replays and held at
    565-571 MiB for five more in one run, and stepped from 574 to 596 MiB between its eighth and ninth in another:
    the allocator's free memory fragmenting, which ``in_use`` does not count."""
    def one_replay() -> tuple[float, float, float]:
        rss: list[int] = []
        heaps: list[Memory] = []

        def after_each() -> None:
            rss.append(rss_kib())
            if len(rss) % MEMORY_EVERY == 0:
                heaps.append(memory())

        replay(after_each)
        heaps.append(memory())
        return (min(m.heap_in_use_kib for m in heaps), min(m.python_blocks for m in heaps),
                statistics.median(rss))

    for _ in range(WARMUP_REPLAYS):
        replay(lambda: None)
    measured = [one_replay() for _ in range(MEASURED_REPLAYS)]
    half = MEASURED_REPLAYS // 2
    figures = {figure: min(m[i] for m in measured[half:]) - min(m[i] for m in measured[:half])
               for i, figure in enumerate(("heap_in_use_kib", "python_blocks", "median_rss_kib"))}
    detail = (f"{name} over {MEASURED_REPLAYS} replays of the cases (after {WARMUP_REPLAYS} to warm up): growth "
              f"{figures}; per replay (heap in use KiB, Python blocks, median RSS KiB) {measured}")
    assert figures["heap_in_use_kib"] < HEAP_GROWTH_LIMIT_KIB, detail
    assert figures["python_blocks"] < PYTHON_BLOCKS_GROWTH_LIMIT, detail
    assert figures["median_rss_kib"] < RSS_GROWTH_LIMIT_KIB, detail
    print(detail)


def fuzz_settings(cases: int) -> settings:
    """Hypothesis settings of a fuzz test of ``cases`` cases: no deadline (loopback RPCs), no database."""
    return settings(max_examples=cases, deadline=None, database=None, derandomize=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.large_base_example])


@dataclass
class Process:
    """A child process of the test, with its log and a readiness probe."""

    name: str
    proc: subprocess.Popen[bytes]
    log: Path
    ready: Callable[[], bool]
    metrics_url: str = ""  # its Prometheus /metrics

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.ready():
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log_tail()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} not ready after {timeout} s:\n{self.log_tail()}")
            time.sleep(0.1)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def memory(self) -> Memory:
        """Its heap figures (``Memory``) now."""
        with urllib.request.urlopen(self.metrics_url, timeout=10.0) as reply:
            text = reply.read().decode()
        samples = {(s.name, s.labels.get("state", "")): s.value
                   for family in text_string_to_metric_families(text) for s in family.samples}
        return Memory(heap_in_use_kib=samples[("trisystem_heap_bytes", "in_use")] / 1024,
                      python_blocks=samples[("trisystem_python_blocks", "")])

    def rss_kib(self) -> int:
        """Resident set size of the process, KiB (from /proc)."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError(f"no VmRSS for pid {self.proc.pid}")

    def log_tail(self, lines: int = 30) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:]) if self.log.exists() else ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def spawn(name: str, args: list[str], log_dir: Path, ready: Callable[[], bool], env: dict[str, str] | None = None
          ) -> Process:
    """``trisystem ARGS`` of this checkout as a child process, its output in ``log_dir/<name>.log``."""
    log = log_dir / f"{name}.log"
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                   "OMP_NUM_THREADS": "1", **(env or {})}
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "trisystem.cli", *args], cwd=ROOT, env=environment,
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return Process(name, proc, log, ready)


@dataclass
class ModelServerProcess(Process):
    """``trisystem serve`` on a free port."""

    address: str = ""

    def serving(self) -> bool:
        """Alive and SERVING (a generous timeout: on two busy cores a health check may queue for a while)."""
        return self.alive() and grpc_serving(self.address, timeout=5.0)

    def channel(self) -> grpc.Channel:
        return grpc.insecure_channel(self.address, options=[("grpc.max_receive_message_length", 64 << 20)])


@dataclass
class OrchestratorProcess(Process):
    """``trisystem orchestrator`` on free ports; its model-server addresses lead nowhere (no task runs)."""

    link_address: str = ""
    http_url: str = ""

    def healthy(self) -> bool:
        return self.alive() and http_json("GET", f"{self.http_url}/api/health", timeout=5.0)[0] == 200


def start_model_server(service: str, backend: str, log_dir: Path, options: tuple[str, ...] = ()
                       ) -> ModelServerProcess:
    """A model server process, SERVING once this returns."""
    port, = free_ports(1, with_metrics=1)
    address = f"127.0.0.1:{port}"
    args = ["serve", service, "--backend", backend, "--port", str(port), "--log-level", "WARNING"]
    for option in options:
        args += ["--option", option]
    base = spawn(f"{service}-{backend}", args, log_dir, lambda: grpc_serving(address), env=ALLOCATOR_ENV)
    metrics = f"http://127.0.0.1:{port + defaults.METRICS_OFFSET}/metrics"
    server = ModelServerProcess(base.name, base.proc, base.log, base.ready, metrics_url=metrics, address=address)
    try:
        server.wait_ready()
    except BaseException:
        server.stop()
        raise
    return server


def start_orchestrator(log_dir: Path) -> OrchestratorProcess:
    """An orchestrator process whose HTTP health answers once this returns."""
    nowhere, http, link = free_ports(3)
    url = f"http://127.0.0.1:{http}"
    args = ["orchestrator", "--http-port", str(http), "--link-port", str(link), "--log-level", "warning",
            *[a for s in ("brain", "cerebellum", "critic") for a in (f"--{s}", f"127.0.0.1:{nowhere}")]]
    base = spawn("orchestrator", args, log_dir, lambda: http_json("GET", f"{url}/api/health", timeout=1.0)[0] == 200,
                 env={"TRISYSTEM_TOKEN": secrets.token_urlsafe(24), "TRISYSTEM_HOME": str(log_dir), **ALLOCATOR_ENV})
    orch = OrchestratorProcess(base.name, base.proc, base.log, base.ready, metrics_url=f"{url}/metrics",
                               link_address=f"127.0.0.1:{link}", http_url=url)
    try:
        orch.wait_ready()
    except BaseException:
        orch.stop()
        raise
    return orch
