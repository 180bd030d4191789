"""Fixtures of the model-server tests: running servers with test-double backends."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from service_doubles import FirstSubtaskBrain, HalfwayCritic, HoldCerebellum

from robot_agent.twin.env import TablewareEnv, TwinConfig
from services.common.testing import RunningServer, serve_in_thread


@pytest.fixture(scope="module")
def env() -> Iterator[TablewareEnv]:
    """A rendering twin without Fallen's push, for backends that read real twin observations."""
    e = TablewareEnv(TwinConfig(render=True, push=False))
    yield e
    e.close()


@pytest.fixture(scope="module")
def brain() -> Iterator[RunningServer]:
    with serve_in_thread("brain", FirstSubtaskBrain()) as srv:
        yield srv


@pytest.fixture(scope="module")
def cerebellum() -> Iterator[RunningServer]:
    with serve_in_thread("cerebellum", HoldCerebellum()) as srv:
        yield srv


@pytest.fixture(scope="module")
def critic() -> Iterator[RunningServer]:
    with serve_in_thread("critic", HalfwayCritic()) as srv:
        yield srv
