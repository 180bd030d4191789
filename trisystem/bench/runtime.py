"""Benchmarks of the robot side of the runtime: transport and control-period jitter.

1. **Transport.** One observation (three raw 224² RGB frames + the 14-D state) -> one (50, 14) action chunk, round
   trip on loopback, with no model on either server:
   - through our contract: ``Cerebellum.Act`` on the real model-server bootstrap (``services.common.server``; the
     request is decoded and validated, the chunk encoded) with a backend that returns zeros;
   - through openpi's protocol: a ``websockets`` server that unpacks and packs with ``openpi_client.msgpack_numpy``,
     called by ``openpi_client``'s ``WebsocketClientPolicy`` exactly as openpi's robot clients do.
   - through our contract over mutual TLS, as between hosts (``trisystem certs``: the server's TLS gate,
     ``trisystem.tls_gate``, in front of the same server; the client presents its certificate): the cost of
     securing the link.
   Every server runs in its own process, all are measured in the same run with interleaved rounds, and the figure
   of merit is the ratio of medians (ours / openpi; goal <= 1.0).
2. **Jitter.** The agent's 20 Hz execute loop driving the twin while the stack runs an episode with the Critic
   evaluating every frame it can: the period error |T - 50 ms| p50/p99 (goal p99 <= 5 ms) and the overruns.

``run()`` prints the figures and returns them; ``trisystem bench`` writes them to JSON.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trisystem.views import CAMERAS

HORIZON = 50
ACTION_DIM = 14


@dataclass(frozen=True)
class TransportConfig:
    """How many round trips to time."""

    rounds: int = 6  # interleaved blocks of each protocol
    per_round: int = 50
    warmup: int = 20
    image_size: int = 224
    subtask: str = "pick and place the large bowl"


def _payload(size: int, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in CAMERAS}
    state = rng.standard_normal(ACTION_DIM).astype(np.float32)
    return images, state


# ---- servers (each in its own process) ---------------------------------------------------------------------


def _zero_cerebellum() -> Any:
    """A Cerebellum backend with no model: the chunk is zeros, so only transport and codec are measured."""
    from services.cerebellum.backend import CerebellumBackend
    from services.common.backend import Card

    class ZeroCerebellum(CerebellumBackend):
        name = "zero"

        def load(self) -> None:
            pass

        def warmup(self) -> None:
            pass

        def card(self) -> Card:
            return Card(backend="zero", horizon=HORIZON)

        def act(self, obs, subtask, horizon):  # noqa: ANN001, ANN201 - the interface's signature
            return np.zeros((horizon, ACTION_DIM), dtype=np.float32)

    return ZeroCerebellum()


def _serve_grpc(ready: Any, stop: Any, pki: str | None = None) -> None:
    from services.common.server import ModelServer, ServerConfig, service_definition
    from trisystem.tls import TLSConfig

    tls = TLSConfig.in_directory(Path(pki), "cerebellum", mutual=True) if pki else None

    async def main() -> None:
        server = ModelServer(service_definition("cerebellum"), _zero_cerebellum(),
                             ServerConfig(port=0, metrics=False, tls=tls))
        await server.start()
        await server.wait_ready(30)
        ready.put(server.port)
        while not stop.is_set():
            await asyncio.sleep(0.1)
        await server.stop(0)

    asyncio.run(main())


def _serve_websocket(ready: Any, stop: Any) -> None:
    import websockets.asyncio.server as ws_server
    from openpi_client import msgpack_numpy

    packer = msgpack_numpy.Packer()
    metadata = {"horizon": HORIZON, "action_dim": ACTION_DIM}

    async def handler(conn: Any) -> None:
        # openpi's WebsocketPolicyServer: metadata first, then one packed reply per packed observation.
        await conn.send(packer.pack(metadata))
        async for message in conn:
            obs = msgpack_numpy.unpackb(message)
            for c in CAMERAS:
                frame = obs[f"observation/images/{c}"]
                if frame.shape[2] != 3:
                    raise ValueError("bad frame")
            await conn.send(packer.pack({"actions": np.zeros((HORIZON, ACTION_DIM), dtype=np.float32)}))

    async def main() -> None:
        async with ws_server.serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            ready.put(port)
            while not stop.is_set():
                await asyncio.sleep(0.1)

    asyncio.run(main())


class _Server:
    """A benchmark server in a child process (spawned: no state shared with the client)."""

    def __init__(self, target: Any, *args: Any) -> None:
        ctx = mp.get_context("spawn")
        self._ready = ctx.Queue()
        self._stop = ctx.Event()
        self._process = ctx.Process(target=target, args=(self._ready, self._stop, *args), daemon=True)
        self._process.start()
        self.port = int(self._ready.get(timeout=120))

    def close(self) -> None:
        self._stop.set()
        self._process.join(5)
        if self._process.is_alive():
            self._process.kill()


# ---- clients -------------------------------------------------------------------------------------------------


class _GrpcClient:
    def __init__(self, port: int, images: dict[str, np.ndarray], state: np.ndarray, subtask: str,
                 pki: Path | None = None) -> None:
        import grpc

        from robot_agent.link import MAX_MESSAGE_BYTES
        from trisystem import codec
        from trisystem.observation import RobotObservation
        from trisystem.tls import TLSConfig
        from trisystem.v1 import cerebellum_pb2, cerebellum_pb2_grpc

        self._codec = codec
        self._pb = cerebellum_pb2
        options = [("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                   ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]
        target = f"127.0.0.1:{port}"
        self._channel = (grpc.insecure_channel(target, options=options) if pki is None else
                         grpc.secure_channel(target, TLSConfig.in_directory(pki, "orchestrator").channel_credentials(),
                                             options=options))
        self._stub = cerebellum_pb2_grpc.CerebellumStub(self._channel)
        self._obs = RobotObservation(images=images, state=state)
        self._subtask = subtask
        self._seq = 0

    def infer(self) -> np.ndarray:
        self._seq += 1
        request = self._pb.ActRequest(subtask=self._subtask, epoch=1)
        self._codec.observation_to_proto(self._obs, robot_id="bench", seq=self._seq, capture_time=time.monotonic(),
                                         out=request.observation)
        chunk = self._stub.Act(request, timeout=5.0)
        return self._codec.chunk_from_proto(chunk)

    def close(self) -> None:
        self._channel.close()


class _OpenpiClient:
    def __init__(self, port: int, images: dict[str, np.ndarray], state: np.ndarray, subtask: str) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self._policy = WebsocketClientPolicy(host="127.0.0.1", port=port)
        self._obs = {**{f"observation/images/{c}": f for c, f in images.items()}, "observation/state": state,
                     "prompt": subtask}

    def infer(self) -> np.ndarray:
        return self._policy.infer(self._obs)["actions"]

    def close(self) -> None:
        self._policy._ws.close()


def _quantiles(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1000.0
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean()), "n": int(a.size)}


def transport(config: TransportConfig | None = None) -> dict[str, Any]:
    """Round-trip figures of both protocols and their ratio."""
    from trisystem import certs

    cfg = config or TransportConfig()
    images, state = _payload(cfg.image_size)
    pki = Path(tempfile.mkdtemp(prefix="trisystem-bench-pki-"))
    certs.init_ca(pki)
    for name in ("cerebellum", "orchestrator"):
        certs.issue(pki, "server", name)
    servers = [_Server(_serve_grpc), _Server(_serve_websocket), _Server(_serve_grpc, str(pki))]
    grpc_server, ws_server, tls_server = servers
    clients: dict[str, Any] = {}
    try:
        clients = {"grpc": _GrpcClient(grpc_server.port, images, state, cfg.subtask),
                   "openpi_websocket": _OpenpiClient(ws_server.port, images, state, cfg.subtask),
                   "grpc_mutual_tls": _GrpcClient(tls_server.port, images, state, cfg.subtask, pki)}
        for client in clients.values():
            for _ in range(cfg.warmup):
                out = client.infer()
            if out.shape != (HORIZON, ACTION_DIM):
                raise RuntimeError(f"benchmark server returned {out.shape}, ({HORIZON}, {ACTION_DIM}) expected")
        samples: dict[str, list[float]] = {name: [] for name in clients}
        for r in range(cfg.rounds):
            order = list(clients) if r % 2 == 0 else list(reversed(clients))  # no protocol always goes first
            for name in order:
                infer = clients[name].infer
                for _ in range(cfg.per_round):
                    t0 = time.perf_counter()
                    infer()
                    samples[name].append(time.perf_counter() - t0)
    finally:
        for client in clients.values():
            client.close()
        for server in servers:
            server.close()
        shutil.rmtree(pki, ignore_errors=True)
    out: dict[str, Any] = {name: _quantiles(s) for name, s in samples.items()}
    payload = sum(f.nbytes for f in images.values()) + state.nbytes
    out["payload_bytes"] = payload
    out["ratio_p50"] = out["grpc"]["p50_ms"] / out["openpi_websocket"]["p50_ms"]
    out["ratio_mean"] = out["grpc"]["mean_ms"] / out["openpi_websocket"]["mean_ms"]
    out["goal_ratio_max"] = 1.0
    out["mutual_tls_over_plaintext_p50"] = out["grpc_mutual_tls"]["p50_ms"] / out["grpc"]["p50_ms"]
    return out


# ---- jitter --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JitterConfig:
    """The episode whose execute loop is measured."""

    scenario: str = "ordered"
    seed: int = 0
    seconds: float = 30.0  # measured span (the episode may end sooner)


def jitter(config: JitterConfig | None = None) -> dict[str, Any]:
    """Run the agent in this process on the twin against a freshly started stack (servers and orchestrator as
    subprocesses, the Critic evaluating every frame) and measure its execute loop during one episode."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.cli import make_robot
    from robot_agent.link import LinkConfig
    from trisystem.launcher import (
        Stack,
        StackConfig,
        control_token,
        free_ports,
        http_json,
        robot_connected,
    )
    from trisystem.run import start_task, wait_task

    cfg = config or JitterConfig()
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, before the twin imports mujoco
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # A stack of its own on free ports, away from a running ``trisystem up``.
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    stack_cfg = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                            critic_port=critic, robot_id="bench-0", with_agent=False)  # the agent runs here, measured
    token = control_token(stack_cfg.home)
    stack = Stack(stack_cfg, token)
    robot = make_robot("twin")
    agent = Agent(robot, AgentConfig(robot_id="bench-0",
                                     link=LinkConfig(target=f"{stack_cfg.host}:{link}")))
    try:
        stack.start()
        stack.wait_ready()
        agent.start()
        deadline = time.monotonic() + 60
        while not robot_connected(stack_cfg):
            if time.monotonic() > deadline:
                raise RuntimeError("the agent did not connect to the benchmark orchestrator")
            time.sleep(0.2)
        task_id = start_task(stack_cfg, token, scenario=cfg.scenario, mode="tri", seed=cfg.seed, time_limit_s=None)
        _wait_executing(agent, 60.0)
        ticks0 = len(agent.stats.periods)
        overruns0 = agent.stats.overruns
        t0 = time.monotonic()
        while time.monotonic() - t0 < cfg.seconds:
            time.sleep(0.5)
        periods = list(agent.stats.periods)[ticks0:]
        overruns = agent.stats.overruns - overruns0
        executed = len(agent.log.executed())
        http_json("POST", f"{stack_cfg.http_url}/api/tasks/{task_id}/stop", token=token)
        final = wait_task(stack_cfg, task_id, timeout_s=60)
        summary = _summary(Path(final["run_dir"]) / "summary.json")
    finally:
        agent.stop()
        robot.close()
        stack.stop()
    nominal = agent.period
    p = np.asarray(periods)
    err = np.abs(p - nominal) * 1000.0
    duration = summary.get("duration_s") or 0.0
    return {"control_hz": 1.0 / nominal, "ticks": int(p.size), "actions_executed": executed,
            "period_mean_ms": float(p.mean() * 1000), "error_p50_ms": float(np.percentile(err, 50)),
            "error_p99_ms": float(np.percentile(err, 99)), "error_max_ms": float(err.max()),
            "overruns": int(overruns), "critic_backend": stack_cfg.critic()[0],
            "critic_evaluations": summary.get("critic_evaluations"),
            "critic_hz": (summary.get("critic_evaluations") or 0) / duration if duration else None,
            "goal_error_p99_ms": 5.0}


def _summary(path: Path, timeout: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            return {}
        time.sleep(0.1)
    return json.loads(path.read_text())


def _wait_executing(agent: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not agent.log.executed():
        if time.monotonic() > deadline:
            raise RuntimeError("the benchmark episode executed no action")
        time.sleep(0.1)


def run() -> dict[str, Any]:
    """Both benchmarks; prints the figures and returns them."""
    cores = os.cpu_count()
    t = transport()
    print(f"transport, obs (3 raw {TransportConfig().image_size}² frames, {t['payload_bytes']} B) -> "
          f"({HORIZON},{ACTION_DIM}) chunk, loopback, {cores} cores:")
    for name in ("grpc", "openpi_websocket", "grpc_mutual_tls"):
        q = t[name]
        print(f"  {name:<17} p50 {q['p50_ms']:.2f} ms  p90 {q['p90_ms']:.2f} ms  p99 {q['p99_ms']:.2f} ms  "
              f"(n={q['n']})")
    print(f"  ratio ours/openpi: p50 {t['ratio_p50']:.2f}, mean {t['ratio_mean']:.2f} (goal <= 1.0); mutual TLS "
          f"/ plaintext p50 {t['mutual_tls_over_plaintext_p50']:.2f}")
    j = jitter()
    print(f"jitter, {j['control_hz']:.0f} Hz execute loop on the twin, critic '{j['critic_backend']}' running: "
          f"period error p50 {j['error_p50_ms']:.2f} ms, p99 {j['error_p99_ms']:.2f} ms (goal <= 5), "
          f"max {j['error_max_ms']:.2f} ms, overruns {j['overruns']} of {j['ticks']} ticks")
    return {"transport": t, "jitter": j}
