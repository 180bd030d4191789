"""Benchmark of the flow Cerebellum: ``Act`` latency on one thread at the shipped K (raw 224² frames in, tiling
and normalization included), and what batching concurrent requests gains (time per request at batch 1, 2, 4, 8).
It times the committed checkpoint (``flow``, else ``flow-dev``), else a freshly built policy of the default recipe
(latency depends on the recipe's sizes, not on the weights' values). ``run() -> dict``."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from services.cerebellum.backend import ActInput
from services.cerebellum.flow.backend import FlowCerebellum, committed_checkpoint
from services.cerebellum.flow.config import get_config
from services.cerebellum.flow.model import FlowPolicy
from services.cerebellum.flow.policy import Policy
from services.cerebellum.flow.processor import Normalizer, TextTable, relative_mask
from services.common.learned.bench import latency, one_thread
from trisystem import vocabulary
from trisystem.observation import RobotObservation
from trisystem.views import CAMERAS

GOALS = {"p50_ms": 40.0, "p99_ms": 80.0}


def _fresh_checkpoint(out: Path) -> None:
    cfg = get_config("small")
    texts = [s.text for s in vocabulary.load().subtasks]
    n, a = cfg.state_dim, cfg.action_dim
    norm = Normalizer(np.zeros(n, np.float32), np.ones(n, np.float32), np.zeros(a, np.float32),
                      np.ones(a, np.float32), relative_mask(a))
    Policy(cfg, FlowPolicy(cfg), norm, TextTable(texts)).save(out)


def run(calls: int = 200) -> dict[str, object]:
    """Latency and batching figures; prints and returns them."""
    with tempfile.TemporaryDirectory() as tmp:
        committed = committed_checkpoint()
        path = committed or Path(tmp) / "fresh"
        if committed is None:
            _fresh_checkpoint(path)
        backend = FlowCerebellum({"checkpoint": str(path)})
        backend.load()
        rng = np.random.default_rng(0)
        obs = [RobotObservation(images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMERAS},
                                state=rng.normal(0, 0.1, 14).astype(np.float32)) for _ in range(8)]
        h = backend.policy.config.horizon if backend.policy else 0
        g = vocabulary.load().subtasks[0].text
        with one_thread():
            single = latency([lambda k=k: backend.act(obs[k % 8], g, h) for k in range(calls)])
            batching = {}
            for b in (1, 2, 4, 8):
                items = [ActInput(obs[k], g, h, seed=k) for k in range(b)]
                t = latency([lambda items=items: backend.act_batch(items) for _ in range(max(10, calls // (2 * b)))])
                batching[str(b)] = {"per_request_ms": t["mean_ms"] / b, "batch_ms": t["mean_ms"]}
    base = batching["1"]["per_request_ms"]
    result = {"checkpoint": str(path) if committed else "untrained, default recipe",
              "horizon": h, "steps": backend.steps, "act": single, "batching": batching,
              "batching_gain_at_8": base / batching["8"]["per_request_ms"],
              "goals": {k: single[k] <= v for k, v in GOALS.items()}}
    print(f"flow Act, one thread, K={backend.steps}, H={h}: p50 {single['p50_ms']:.2f} ms, p99 "
          f"{single['p99_ms']:.2f} ms (goals <= 40 / 80)")
    print("batching: " + ", ".join(f"batch {b}: {v['per_request_ms']:.2f} ms/request" for b, v in batching.items())
          + f" (x{result['batching_gain_at_8']:.2f} at 8)")
    return result
