"""Latency of a learned model the way a server answers: one observation at a time, on one thread."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """torch on one thread inside the block (a server's default), restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def latency(calls: list[Callable[[], object]], warmup: int = 5) -> dict[str, float]:
    """Time each call once after ``warmup`` untimed ones (the first calls, repeated): p50, p99, mean in ms, the
    rate it sustains, and the thread count."""
    if not calls:
        raise ValueError("no calls to time")
    for i in range(warmup):
        calls[i % len(calls)]()
    times = []
    for call in calls:
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1000
    return {"calls": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "hz": float(1000.0 / ms.mean()), "threads": torch.get_num_threads()}
