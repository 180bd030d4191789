"""Fixtures of the twin tests: one simulation per module (building the model takes a moment)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from robot_agent.twin.env import TablewareEnv, TwinConfig
from trisystem import vocabulary
from trisystem.vocabulary import Vocabulary


@pytest.fixture(scope="module")
def env() -> Iterator[TablewareEnv]:
    """A twin without rendering."""
    e = TablewareEnv(TwinConfig(render=False))
    yield e
    e.close()


@pytest.fixture(scope="module")
def vocab() -> Vocabulary:
    return vocabulary.load()
