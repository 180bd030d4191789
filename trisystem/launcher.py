"""The embedded default deployment: the five processes on loopback, no Docker (``docs/architecture.md``,
"Processes and ports").

``Stack`` starts the Brain, Cerebellum and Critic servers, the orchestrator and the twin agent as subprocesses
and ``wait_ready`` returns once every model server's gRPC health says SERVING, the orchestrator's ``/api/health``
answers and the agent is connected. The commands that use it are in ``trisystem.run``.

Each child's output goes to ``$TRISYSTEM_HOME/runs/stack/<name>.log``. On Linux every child dies with the process
that started it (``PR_SET_PDEATHSIG``), so a launcher killed with SIGKILL leaves no server holding its ports.
"""

from __future__ import annotations

import contextlib
import ctypes
import http.client
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trisystem import defaults
from trisystem.tls import CA_FILE, TLSConfig

REPO = Path(__file__).resolve().parent.parent
LEARNED_BRAIN = REPO / "models" / "brain" / "tiny"
LEARNED_CRITIC = REPO / "models" / "critic" / "tiny"
LEARNED_CEREBELLUM = REPO / "models" / "cerebellum" / "flow"
TOKEN_ENV = "TRISYSTEM_TOKEN"
HOME_ENV = "TRISYSTEM_HOME"
PR_SET_PDEATHSIG = 1  # linux/prctl.h


class StackError(RuntimeError):
    """The stack could not be brought up (or a task could not be run); the message says which part and why."""


def home_dir() -> Path:
    """``$TRISYSTEM_HOME`` or the working directory: where ``runs/`` goes."""
    return Path(os.environ.get(HOME_ENV) or Path.cwd()).resolve()


@dataclass
class StackConfig:
    """Ports and backends of the local stack (docs/architecture.md, "Processes and ports")."""

    host: str = "127.0.0.1"
    http_port: int = defaults.HTTP_PORT
    link_port: int = defaults.LINK_PORT
    brain_port: int = defaults.BRAIN_PORT
    cerebellum_port: int = defaults.CEREBELLUM_PORT
    critic_port: int = defaults.CRITIC_PORT
    brain_backend: str | None = None  # None: the learned Brain if its checkpoint exists, else the oracle
    cerebellum_backend: str | None = None  # None: the learned flow policy if its checkpoint exists, else scripted
    critic_backend: str | None = None  # None: the learned critic if its checkpoint exists, else the oracle
    # ``key=value`` options of each model server's backend (``trisystem serve ... --option``)
    brain_options: tuple[str, ...] = ()
    cerebellum_options: tuple[str, ...] = ()
    critic_options: tuple[str, ...] = ()
    robot: str = "twin"
    robot_id: str = defaults.ROBOT_ID
    robots: int = 1  # twin agents on the one orchestrator (``robot_ids``)
    clock: str = "wall"  # the agents' clock: "wall" (real time) or "sim" (lockstep, for evaluation)
    home: Path = field(default_factory=home_dir)
    health_timeout_s: float = 180.0
    agent_log: Path | None = None  # the agent's per-tick JSON lines, if wanted
    with_agent: bool = True  # False: the caller runs the agent itself (tests and the jitter benchmark do)
    orchestrator_args: tuple[str, ...] = ()  # extra ``trisystem orchestrator`` options (e.g. a shorter time limit)
    log_dir: Path | None = None  # default <home>/runs/stack
    # A ``trisystem certs`` directory: mutual TLS on every gRPC link, each process with the certificate of its name
    # (brain, cerebellum, critic, orchestrator, the robot id). None: plaintext, for loopback only.
    tls_dir: Path | None = None

    def tls(self, name: str, *, server: bool = True) -> TLSConfig | None:
        """The TLS configuration of child ``name`` (a server requires client certificates), or of the robot id
        (``server=False``); None without ``tls_dir``."""
        if self.tls_dir is None:
            return None
        return TLSConfig.in_directory(self.tls_dir, name, mutual=server)

    def tls_flags(self, name: str, *, server: bool = True) -> list[str]:
        """The ``--tls-*`` flags of child ``name``; none without ``tls_dir``."""
        config = self.tls(name, server=server)
        return [] if config is None else config.flags()

    def agent_log_of(self, robot_id: str) -> Path | None:
        """Where robot ``robot_id``'s agent writes its records: ``agent_log`` for one robot, ``<stem>-<id><suffix>``
        beside it for several (one writer per file)."""
        if self.agent_log is None or self.robots == 1:
            return self.agent_log
        return self.agent_log.with_name(f"{self.agent_log.stem}-{robot_id}{self.agent_log.suffix}")

    def brain(self) -> tuple[str, list[str]]:
        """The Brain backend and its options: ``florence2`` on ``models/brain/tiny`` when present."""
        return _backend(self.brain_backend, self.brain_options, "florence2", LEARNED_BRAIN, "oracle")

    def critic(self) -> tuple[str, list[str]]:
        """The Critic backend and its options: ``florence2`` on ``models/critic/tiny`` when present."""
        return _backend(self.critic_backend, self.critic_options, "florence2", LEARNED_CRITIC, "oracle")

    def cerebellum(self) -> tuple[str, list[str]]:
        """The Cerebellum backend and its options: ``flow`` on ``models/cerebellum/flow`` when present."""
        return _backend(self.cerebellum_backend, self.cerebellum_options, "flow", LEARNED_CEREBELLUM, "scripted")

    def robot_ids(self) -> list[str]:
        """The agents' robot ids: ``robot_id`` for one robot, ``robot_id-0`` ... for several."""
        if self.robots < 1:
            raise ValueError(f"robots must be >= 1, got {self.robots}")
        return [self.robot_id] if self.robots == 1 else [f"{self.robot_id}-{i}" for i in range(self.robots)]

    @property
    def http_url(self) -> str:
        return f"http://{self.host}:{self.http_port}"


def _backend(named: str | None, options: tuple[str, ...], learned: str, checkpoint: Path, stand_in: str
             ) -> tuple[str, list[str]]:
    """A model server's backend and its ``--option`` flags: the one named, else ``learned`` on ``checkpoint`` when
    that is committed, else the twin's ``stand_in``."""
    if named is not None:
        return named, _options(options)
    if checkpoint.is_dir():
        return learned, _options((f"checkpoint={checkpoint}", *options))
    return stand_in, _options(options)


def _options(pairs: tuple[str, ...]) -> list[str]:
    return [arg for pair in pairs for arg in ("--option", pair)]


@dataclass
class Child:
    """One process of the stack and how to tell that it is ready."""

    name: str
    argv: list[str]
    ready: Callable[[], bool]
    what: str  # what ``ready`` waits for, for messages
    log: Path | None = None
    process: subprocess.Popen[bytes] | None = None

    def log_tail(self, lines: int = 15) -> str:
        if self.log is None or not self.log.exists():
            return ""
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])


def grpc_serving(address: str, timeout: float = 1.0, tls: TLSConfig | None = None) -> bool:
    """Whether the gRPC server at ``address`` reports SERVING on its overall health (over TLS with ``tls``)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    channel = (grpc.insecure_channel(address) if tls is None
               else grpc.secure_channel(address, tls.channel_credentials()))
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""),
                                                              timeout=timeout)
        except grpc.RpcError:
            return False
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def http_json(method: str, url: str, body: dict[str, Any] | None = None, token: str | None = None,
              timeout: float = 5.0) -> tuple[int, Any]:
    """One HTTP request with a JSON body/answer: ``(status, decoded body)``; ``(0, reason)`` if nothing answered."""
    data = json.dumps(body).encode() if body is not None else None
    request = urllib.request.Request(url, data=data, method=method)
    request.add_header("Accept", "application/json")
    if data is not None:
        request.add_header("Content-Type", "application/json")
    if token:
        request.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(request, timeout=timeout) as reply:
            raw = reply.read()
            return reply.status, json.loads(raw) if raw else None
    except urllib.error.HTTPError as e:
        raw = e.read()
        try:
            return e.code, json.loads(raw)
        except ValueError:
            return e.code, raw.decode(errors="replace")
    except (urllib.error.URLError, OSError, http.client.HTTPException) as e:  # not HTTP there (yet)
        return 0, str(e)


def port_free(host: str, port: int) -> bool:
    """Whether nothing listens on ``host:port`` (a bind test, as the servers will bind)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the servers do: TIME_WAIT is no conflict
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def _ephemeral_low() -> int:
    """The first port the kernel hands out to outgoing connections. A server port at or above it can be taken by
    a client's own connection to it before the server binds: retrying a connect to a port nothing listens on, a
    socket whose source port happens to equal it connects to itself (TCP simultaneous open) and reads back its own
    request (``make test`` failed on "BadStatusLine: GET /api/health HTTP/1.1")."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_ports(n: int, host: str = "127.0.0.1", with_metrics: int = 0) -> list[int]:
    """``n`` ports free right now; the first ``with_metrics`` also have port + 1000 free (model servers).

    No chosen port is another one's metrics port: a collision there put a model server's Prometheus endpoint on
    the orchestrator's HTTP port in one CI run.
    """
    rng = random.Random()
    out: list[int] = []
    taken: set[int] = set()
    top = min(40000, _ephemeral_low()) - defaults.METRICS_OFFSET
    if top < 21000:  # a kernel that hands out ports from low down: no range is safe, keep the usual one
        top = 40000 - defaults.METRICS_OFFSET
    while len(out) < n:
        p = rng.randrange(20000, top)
        need = [p, p + defaults.METRICS_OFFSET] if len(out) < with_metrics else [p]
        if taken.isdisjoint(need) and all(port_free(host, q) for q in need):
            out.append(p)
            taken.update(need)
    return out


def orchestrator_up(config: StackConfig) -> bool:
    """Whether an orchestrator answers ``/api/health`` at the configured port."""
    status, _ = http_json("GET", f"{config.http_url}/api/health", timeout=1.0)
    return status == 200


def robot_connected(config: StackConfig, robot_id: str | None = None) -> bool:
    """Whether the orchestrator lists ``robot_id`` among its connected agents."""
    status, robots = http_json("GET", f"{config.http_url}/api/robots", timeout=1.0)
    wanted = robot_id or config.robot_id
    return status == 200 and any(r.get("id") == wanted for r in robots or [])


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel SIGKILL the child when the thread that spawned it dies (Linux's
    ``PR_SET_PDEATHSIG``); None on other systems.

    SIGKILL, not SIGTERM: a parent that died abruptly cannot wait for a graceful stop, and only an immediate exit
    frees the ports at once for the next start. ``prctl`` is resolved here, in the parent, so the child runs no
    library loading between ``fork`` and ``exec``.
    """
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:  # the parent died before prctl took effect: nobody would ever stop this child
            os._exit(1)

    return preexec


class Stack:
    """The five processes of the local stack, started and stopped together.

    Children die with the thread that spawned them (``die_with_parent``): start and restart them from a thread that
    lives as long as the stack, such as the main thread.
    """

    def __init__(self, config: StackConfig, token: str) -> None:
        self.config = config
        self.token = token
        self.log_dir = config.log_dir or config.home / "runs" / "stack"
        self.children = self._children()

    def _children(self) -> list[Child]:
        c = self.config
        cli = [sys.executable, "-m", "trisystem.cli"]
        brain, brain_options = c.brain()
        critic, critic_options = c.critic()
        cerebellum, cerebellum_options = c.cerebellum()

        probe = c.tls("orchestrator")  # the health probes present the orchestrator's certificate

        def server(name: str, backend: str, port: int, extra: list[str]) -> Child:
            address = f"{c.host}:{port}"
            return Child(name, [*cli, "serve", name, "--backend", backend, "--host", c.host, "--port", str(port),
                                "--metrics-port", str(port + defaults.METRICS_OFFSET), *c.tls_flags(name), *extra],
                         lambda: grpc_serving(address, tls=probe), f"gRPC health SERVING on {address}")

        def agent(robot_id: str) -> Child:
            argv = [*cli, "agent", "--robot", c.robot, "--orchestrator", f"{c.host}:{c.link_port}",
                    "--robot-id", robot_id, "--clock", c.clock, *c.tls_flags(robot_id, server=False)]
            if c.agent_log is not None:
                argv += ["--log", str(c.agent_log_of(robot_id))]
            return Child("agent" if c.robots == 1 else f"agent-{robot_id}", argv,
                         lambda: robot_connected(c, robot_id), f"robot {robot_id} listed by GET /api/robots")

        children = [
            server("brain", brain, c.brain_port, brain_options),
            server("cerebellum", cerebellum, c.cerebellum_port, cerebellum_options),
            server("critic", critic, c.critic_port, critic_options),
            Child("orchestrator", [*cli, "orchestrator", "--host", c.host, "--http-port", str(c.http_port),
                                   "--link-port", str(c.link_port), "--brain", f"{c.host}:{c.brain_port}",
                                   "--cerebellum", f"{c.host}:{c.cerebellum_port}",
                                   "--critic", f"{c.host}:{c.critic_port}", *c.tls_flags("orchestrator"),
                                   *c.orchestrator_args],
                  lambda: orchestrator_up(c), f"GET {c.http_url}/api/health = 200"),
        ]
        if c.with_agent:
            children += [agent(robot_id) for robot_id in c.robot_ids()]
        return children

    def child(self, name: str) -> Child:
        """The child called ``name`` ("brain", "cerebellum", "critic", "orchestrator", "agent")."""
        for ch in self.children:
            if ch.name == name:
                return ch
        raise KeyError(f"no child {name!r}; children: {[c.name for c in self.children]}")

    def ports(self) -> list[int]:
        """Every port the stack listens on: gRPC and metrics of each server, the orchestrator's two."""
        c = self.config
        servers = (c.brain_port, c.cerebellum_port, c.critic_port)
        return [*servers, *(p + defaults.METRICS_OFFSET for p in servers), c.http_port, c.link_port]

    def start(self) -> None:
        """Spawn every child (all at once: the agent and the orchestrator redial until their peers are up).

        ``StackError`` if a port is taken: a health check would otherwise pass against someone else's server.
        """
        taken = [p for p in self.ports() if not port_free(self.config.host, p)]
        if taken:
            raise StackError(f"ports already in use on {self.config.host}: {taken} (another stack running?)")
        self._check_certificates()
        for ch in self.children:
            self._spawn(ch)

    def _check_certificates(self) -> None:
        """With ``tls_dir``, every child's certificate must be there; ``StackError`` naming the commands that make
        the missing ones."""
        c = self.config
        if c.tls_dir is None:
            return
        kinds = {"brain": "server", "cerebellum": "server", "critic": "server", "orchestrator": "server",
                 c.robot_id: "robot"}
        missing = [] if (c.tls_dir / CA_FILE).is_file() else [f"trisystem certs init --dir {c.tls_dir}"]
        for name, kind in kinds.items():
            config = TLSConfig.in_directory(c.tls_dir, name)
            if not all(path is not None and path.is_file() for path in (config.cert, config.key)):
                missing.append(f"trisystem certs issue {kind} {name} --dir {c.tls_dir}")
        if missing:
            raise StackError(f"certificates missing in {c.tls_dir}; make them with:\n  " + "\n  ".join(missing))

    def _spawn(self, ch: Child) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # The children's TLS comes from the flags above alone: TLS settings in this shell must not leak into them.
        env = {k: v for k, v in os.environ.items() if not k.startswith(("TRISYSTEM_TLS_", "TRISYSTEM_HTTPS_"))}
        env.update({TOKEN_ENV: self.token, HOME_ENV: str(self.config.home)})
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        ch.log = self.log_dir / f"{ch.name}.log"
        with ch.log.open("ab") as log:
            # Own session: a Ctrl-C in the terminal reaches only the launcher, which stops children in order.
            ch.process = subprocess.Popen(ch.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          env=env, cwd=self.config.home, start_new_session=True,
                                          preexec_fn=die_with_parent())

    def respawn(self, name: str) -> Child:
        """Start child ``name`` again after it exited, without waiting for it to be ready."""
        ch = self.child(name)
        if ch.process is not None and ch.process.poll() is None:
            raise StackError(f"{name} is still running (pid {ch.process.pid})")
        self._spawn(ch)
        return ch

    def restart(self, name: str, timeout: float = 60.0) -> None:
        """Start child ``name`` again (after ``kill``) and wait until it is ready."""
        ch = self.respawn(name)
        deadline = time.monotonic() + timeout
        while not ch.ready():
            self._check_alive(ch)
            if time.monotonic() > deadline:
                raise StackError(f"{name} not ready {timeout:.0f} s after restart; log {ch.log}:\n{ch.log_tail()}")
            time.sleep(0.2)

    def wait_ready(self, timeout: float | None = None, progress: Callable[[str], None] | None = None) -> float:
        """Block until every child is ready; returns the seconds it took. ``StackError`` if one exits or times out."""
        t0 = time.monotonic()
        deadline = t0 + (timeout if timeout is not None else self.config.health_timeout_s)
        pending = list(self.children)
        while pending:
            for ch in list(pending):
                self._check_alive(ch)
                if ch.ready():
                    pending.remove(ch)
                    if progress:
                        progress(f"{ch.name} ready ({ch.what}) after {time.monotonic() - t0:.1f} s")
            if pending and time.monotonic() > deadline:
                ch = pending[0]
                raise StackError(f"{ch.name} not ready after {time.monotonic() - t0:.0f} s (waiting for {ch.what}); "
                                 f"log {ch.log}:\n{ch.log_tail()}")
            if pending:
                time.sleep(0.25)
        return time.monotonic() - t0

    def _check_alive(self, ch: Child) -> None:
        if ch.process is not None and ch.process.poll() is not None:
            raise StackError(f"{ch.name} exited with code {ch.process.returncode}; log {ch.log}:\n{ch.log_tail()}")

    def dead(self) -> list[Child]:
        """Children that have exited."""
        return [ch for ch in self.children if ch.process is not None and ch.process.poll() is not None]

    def kill(self, name: str) -> None:
        """SIGKILL one child (tests use this to fail a server mid-episode)."""
        ch = self.child(name)
        if ch.process is not None and ch.process.poll() is None:
            ch.process.kill()
            ch.process.wait(5)

    def stop(self, timeout: float = 5.0) -> list[str]:
        """SIGTERM every child, the agent first and the model servers last; SIGKILL what is left after ``timeout``.

        Returns the children still there 5 s after their SIGKILL (a process stuck in the kernel), as "name (pid N)":
        the caller reports them rather than failing the stop of the others.
        """
        running = [ch for ch in reversed(self.children) if ch.process is not None and ch.process.poll() is None]
        for ch in running:
            with contextlib.suppress(ProcessLookupError):
                ch.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        stuck = []
        for ch in running:
            try:
                ch.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                ch.process.kill()
                try:
                    ch.process.wait(5)
                except subprocess.TimeoutExpired:
                    stuck.append(f"{ch.name} (pid {ch.process.pid})")
        return stuck

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def control_token(home: Path) -> str:
    """The control-panel token: ``$TRISYSTEM_TOKEN``, else the orchestrator's token file (created if absent)."""
    from orchestrator.api.auth import resolve_token

    return resolve_token(home)
