"""Fixtures of the fuzz tests: model servers started per module, a log folder, and a real twin observation."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from fuzz_procs import ModelServerProcess, start_model_server

from trisystem import codec
from trisystem.v1 import common_pb2
from trisystem.views import CAMERAS


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-logs")


@pytest.fixture(scope="module")
def twin_observation() -> common_pb2.Observation:
    """A real twin observation (Ordered, seed 0: privileged truth and state) with seeded 224² frames of the
    three cameras, raw."""
    from services.common.twin import warmup_observation

    obs = warmup_observation()
    rng = np.random.default_rng(0)
    obs.images = {c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in CAMERAS}
    return codec.observation_to_proto(obs, robot_id="fuzz-0", seq=1, capture_time=1.0)


@pytest.fixture(scope="module")
def server_factory(log_dir: Path) -> Iterator[Callable[..., ModelServerProcess]]:
    """Start model servers for this module; all are stopped when it ends."""
    started: list[ModelServerProcess] = []

    def start(service: str, backend: str, *options: str) -> ModelServerProcess:
        server = start_model_server(service, backend, log_dir, options)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()
