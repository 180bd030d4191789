"""Benchmark of the learned Brain: ``Plan`` latency through the ``florence2`` backend on one thread (three raw 224²
frames in, tiling, the encoder pass and the constrained decoding over every allowed answer included). It times the
committed checkpoint when there is one, else a freshly built model of the tiny recipe (latency does not depend on
the weights' values). ``run() -> dict``."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import numpy as np

from services.brain.learned import model as M
from services.brain.learned.backend import DEFAULT_CHECKPOINT, Florence2Brain
from services.common.backend import NoAnswer
from services.common.learned.bench import latency, one_thread
from trisystem import vocabulary
from trisystem.observation import RobotObservation

GOALS = {"p50_ms": 60.0, "p99_ms": 120.0}


def plan_latency(backend: Florence2Brain, calls: int = 100) -> dict[str, float]:
    """``Plan`` latency of a loaded backend on one thread, over random frames and every memory the runtime sends
    (a ``no_plan`` answer costs the same model time and counts)."""
    if backend.brain is None:
        raise RuntimeError("plan_latency needs a loaded backend")
    v, recipe = vocabulary.load(), backend.brain.recipe
    rng = np.random.default_rng(0)
    frames = [RobotObservation(images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in recipe.cameras},
                               state=np.zeros(14, np.float32)) for _ in range(8)]
    mems = M.memories(recipe.train.arm_explicit)

    def call(k: int) -> None:
        with contextlib.suppress(NoAnswer):
            backend.plan(frames[k % len(frames)], v.instruction, mems[k % len(mems)])

    with one_thread():
        return latency([lambda k=k: call(k) for k in range(calls)])


def run(calls: int = 200) -> dict[str, object]:
    """Latency figures; prints and returns them."""
    with tempfile.TemporaryDirectory() as tmp:
        path = DEFAULT_CHECKPOINT
        if not (path / M.META_FILE).exists():
            path = Path(tmp) / "fresh"
            M.build(M.TINY).save(path)
        backend = Florence2Brain({"checkpoint": str(path)})
        backend.load()
        lat = plan_latency(backend, calls)
    result = {"checkpoint": str(path) if path == DEFAULT_CHECKPOINT else "untrained, tiny recipe", "plan": lat,
              "goals": {k: lat[k] <= v for k, v in GOALS.items()}}
    print(f"learned Brain Plan, one thread: p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms "
          f"(goals <= 60 / 120)")
    return result
