"""Benchmark of the model servers on loopback: round-trip latency of Plan, Act and Evaluate against server-side
model time, with real twin observations (three raw 224x224 frames plus privileged truth) and the twin's
oracle/scripted backends. The servers run in this process on their own event-loop thread.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np

from services.common.testing import RunningServer, serve_in_thread
from trisystem import vocabulary
from trisystem.codec import observation_to_proto
from trisystem.v1 import brain_pb2, brain_pb2_grpc, cerebellum_pb2, cerebellum_pb2_grpc, critic_pb2, critic_pb2_grpc

os.environ.setdefault("MUJOCO_GL", "egl")  # before run() imports the twin (and mujoco)


def _percentiles(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
            "mean_ms": round(float(a.mean()), 3)}


def _measure(call: Callable[[], float], n: int, warm: int = 5) -> dict[str, Any]:
    for _ in range(warm):
        call()
    rtt, model = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        model.append(call())
        rtt.append(time.perf_counter() - t0)
    return {"round_trip": _percentiles(rtt), "model": _percentiles(model), "calls": n}


def _channel(srv: RunningServer) -> grpc.Channel:
    limit = srv.server.config.max_message_bytes
    return grpc.insecure_channel(srv.address, options=[("grpc.max_send_message_length", limit),
                                                       ("grpc.max_receive_message_length", limit)])


def run(calls: int = 200) -> dict[str, Any]:
    """Measure each service ``calls`` times on one observation; print and return the figures."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig

    vocab = vocabulary.load()
    env = TablewareEnv(TwinConfig(render=True))
    try:
        obs = observation_to_proto(env.reset("ordered", 0), robot_id="bench", seq=1, capture_time=0.0)
    finally:
        env.close()
    subtask = vocab.subtasks[0].text
    results: dict[str, Any] = {"request_bytes": obs.ByteSize(), "cameras": len(obs.images)}
    with serve_in_thread("critic", "oracle") as srv:
        stub = critic_pb2_grpc.CriticStub(_channel(srv))
        req = critic_pb2.EvaluateRequest(observation=obs, subtask=subtask)
        results["critic_evaluate"] = _measure(lambda: stub.Evaluate(req, timeout=5).model_seconds, calls)
    with serve_in_thread("brain", "oracle") as srv:
        stub_b = brain_pb2_grpc.BrainStub(_channel(srv))
        req_b = brain_pb2.PlanRequest(observation=obs, instruction=vocab.instruction)
        results["brain_plan"] = _measure(lambda: stub_b.Plan(req_b, timeout=5).model_seconds, calls)
    with serve_in_thread("cerebellum", "scripted") as srv:
        stub_c = cerebellum_pb2_grpc.CerebellumStub(_channel(srv))
        req_c = cerebellum_pb2.ActRequest(observation=obs, subtask=subtask, epoch=1)
        results["cerebellum_act"] = _measure(lambda: stub_c.Act(req_c, timeout=10).model_seconds, max(20, calls // 4))
    for name in ("critic_evaluate", "brain_plan", "cerebellum_act"):
        r = results[name]
        print(f"{name:16s} round trip p50 {r['round_trip']['p50_ms']:7.2f} ms  p99 {r['round_trip']['p99_ms']:7.2f} ms"
              f"   model p50 {r['model']['p50_ms']:7.2f} ms   ({r['calls']} calls)")
    print(f"request size {results['request_bytes']} bytes ({results['cameras']} raw frames + state + truth)")
    return results


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
