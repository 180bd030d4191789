"""The epoch-aware action buffer: flushes are floor bumps, stale chunks are refused, chunks align on arrival."""

import numpy as np
import pytest

from robot_agent.buffer import ActionBuffer


def chunk(h: int, value: float) -> np.ndarray:
    return np.full((h, 14), value, dtype=np.float32) + np.arange(h, dtype=np.float32)[:, None]


def test_pops_in_order_then_empty() -> None:
    b = ActionBuffer()
    assert b.pop() is None
    assert b.put_chunk(chunk(3, 0.0), epoch=1, observation_seq=7).accepted
    assert len(b) == 3
    got = [b.pop() for _ in range(3)]
    assert [g.index for g in got] == [0, 1, 2]
    assert all(g.epoch == 1 and g.observation_seq == 7 for g in got)
    assert got[2].action[0] == 2.0
    assert b.pop() is None
    assert len(b) == 0


def test_flush_drops_older_epochs_without_touching_actions() -> None:
    b = ActionBuffer()
    b.put_chunk(chunk(50, 0.0), epoch=1, observation_seq=1)
    b.pop()
    b.flush(2)
    assert len(b) == 0
    assert b.pop() is None
    assert b.floor_epoch == 2


def test_flush_never_lowers_the_floor() -> None:
    b = ActionBuffer()
    b.flush(5)
    b.flush(3)
    assert b.floor_epoch == 5


def test_late_chunk_of_older_epoch_is_refused() -> None:
    b = ActionBuffer()
    b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=1)
    b.flush(2)
    admission = b.put_chunk(chunk(10, 5.0), epoch=1, observation_seq=2)
    assert not admission.accepted
    assert "stale epoch 1 < 2" in admission.reason
    assert b.pop() is None
    assert b.put_chunk(chunk(10, 9.0), epoch=2, observation_seq=3).accepted
    assert b.pop().epoch == 2


def test_newer_epoch_chunk_implies_flush() -> None:
    b = ActionBuffer()
    b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=1)
    assert b.put_chunk(chunk(10, 3.0), epoch=4, observation_seq=2).accepted
    assert b.floor_epoch == 4
    assert not b.put_chunk(chunk(10, 0.0), epoch=3, observation_seq=3).accepted
    assert b.pop().epoch == 4


def test_new_chunk_replaces_and_skips_executed_actions() -> None:
    b = ActionBuffer()
    b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=1)
    b.pop()
    a = b.put_chunk(chunk(10, 100.0), epoch=1, observation_seq=2, skip=3)
    assert a.accepted and a.queued == 7
    first = b.pop()
    assert first.index == 3 and first.action[0] == 103.0 and first.observation_seq == 2


def test_out_of_order_reply_of_same_epoch_is_refused() -> None:
    b = ActionBuffer()
    b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=5)
    assert not b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=4).accepted
    assert b.put_chunk(chunk(10, 0.0), epoch=1, observation_seq=6).accepted


def test_chunk_fully_elapsed_is_refused() -> None:
    b = ActionBuffer()
    assert not b.put_chunk(chunk(5, 0.0), epoch=1, observation_seq=1, skip=5).accepted


def test_bad_arguments() -> None:
    b = ActionBuffer()
    with pytest.raises(ValueError, match="shape"):
        b.put_chunk(np.zeros(14, dtype=np.float32), epoch=1, observation_seq=1)
    with pytest.raises(ValueError, match="skip"):
        b.put_chunk(chunk(5, 0.0), epoch=1, observation_seq=1, skip=-1)


def test_remembers_when_and_why_it_ran_dry() -> None:
    b = ActionBuffer()
    assert b.dry is None
    b.put_chunk(chunk(2, 0.0), epoch=1, observation_seq=1)
    b.pop()
    assert b.dry is None  # one action left
    b.pop()
    assert b.dry is not None and b.dry.cause == "exhausted"
    b.put_chunk(chunk(5, 0.0), epoch=1, observation_seq=2)
    assert b.dry is None
    b.flush(1)  # no newer epoch: nothing went stale
    assert b.dry is None
    b.flush(2)
    assert b.dry.cause == "flushed"
    flushed = b.dry
    b.clear()  # already empty: the moment it ran dry stays the flush
    assert b.dry == flushed
    b.put_chunk(chunk(5, 0.0), epoch=2, observation_seq=3)
    b.clear()
    assert b.dry.cause == "cleared" and b.dry.time >= flushed.time
