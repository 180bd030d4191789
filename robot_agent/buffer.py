"""The agent's epoch-aware action buffer (docs/architecture.md, "Data flow").

Every chunk carries the plan epoch it was made for. A replan bumps the epoch; ``flush(epoch)`` only raises the
buffer's floor epoch, and ``pop`` drops whatever lies below the floor when it reaches it, so flushing is an epoch
bump, not a scan. Chunks of an epoch below the floor are refused on arrival.

A chunk answers one observation. By the time it arrives the robot has executed more actions of the previous chunk,
so the new chunk replaces what is buffered and starts at the action aligned with "now": ``skip`` actions (those
executed since the observation was captured) are dropped from its head.

The buffer remembers when and why it last ran dry (``dry``): its last action was popped (``exhausted``), a flush
made what it held stale (``flushed``), or it was cleared while holding actions (``cleared``). The agent compares
that moment with the tick that first held, which is how "the robot holds within one tick of its buffer running
dry" is measured.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BufferedAction:
    """One action popped from the buffer, with the plan epoch and chunk it came from."""

    action: np.ndarray
    epoch: int
    observation_seq: int
    index: int  # position inside its chunk


@dataclass(frozen=True)
class Admission:
    """What ``put_chunk`` did with a chunk."""

    accepted: bool
    reason: str = ""  # why a chunk was refused
    queued: int = 0  # actions of the chunk now buffered
    kind: str = ""  # the refusal as a metric label: "stale_epoch", "out_of_order" or "elapsed"


@dataclass(frozen=True)
class Dry:
    """The moment the buffer last ran dry (monotonic seconds) and why: ``exhausted``, ``flushed`` or ``cleared``."""

    time: float
    cause: str


class ActionBuffer:
    """Thread-safe buffer holding the remainder of the newest accepted chunk; floor epoch set by flushes.

    The link thread calls ``put_chunk`` and ``flush``; the execute loop calls ``pop``.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._floor = 0  # no action of an epoch below this is ever popped
        self._chunk: np.ndarray | None = None
        self._chunk_epoch = 0
        self._chunk_seq = 0
        self._next = 0  # index of the next action to pop in the current chunk
        self._dry: Dry | None = None

    @property
    def dry(self) -> Dry | None:
        """When and why the buffer last ran dry; None while it holds actions (or before it ever held any)."""
        with self._lock:
            return self._dry

    def _holding(self) -> bool:
        """Whether actions of a current epoch remain (call with the lock held)."""
        return self._chunk is not None and self._chunk_epoch >= self._floor and self._next < len(self._chunk)

    @property
    def floor_epoch(self) -> int:
        """The oldest epoch whose actions may still be executed."""
        return self._floor

    def flush(self, epoch: int) -> None:
        """Drop every buffered action of an epoch older than ``epoch`` (a floor bump; never lowers it)."""
        with self._lock:
            holding = self._holding()
            self._floor = max(self._floor, int(epoch))
            if holding and not self._holding():
                self._dry = Dry(time.monotonic(), "flushed")

    def clear(self) -> None:
        """Drop everything buffered, whatever its epoch (a new episode, a rejected chunk)."""
        with self._lock:
            if self._holding():
                self._dry = Dry(time.monotonic(), "cleared")
            self._chunk = None
            self._next = 0

    def put_chunk(self, actions: np.ndarray, *, epoch: int, observation_seq: int, skip: int = 0) -> Admission:
        """Buffer ``actions[skip:]`` of a chunk for ``epoch``, replacing what is buffered.

        A chunk of an epoch below the floor is refused, and so is one answering an older observation than the
        buffered chunk of the same epoch (out-of-order replies). A chunk of a newer epoch raises the floor to it: a plan
        for epoch e makes every older plan obsolete even if its ``Flush`` has not arrived yet.
        """
        if actions.ndim != 2:
            raise ValueError(f"chunk must be (H, action_dim), got shape {actions.shape}")
        if skip < 0:
            raise ValueError(f"skip must be >= 0, got {skip}")
        with self._lock:
            if epoch < self._floor:
                return Admission(False, f"stale epoch {epoch} < {self._floor}", kind="stale_epoch")
            if epoch == self._chunk_epoch and self._chunk is not None and observation_seq < self._chunk_seq:
                return Admission(False, f"answers observation {observation_seq}, older than the buffered chunk's "
                                        f"{self._chunk_seq}", kind="out_of_order")
            if skip >= len(actions):
                return Admission(False, f"nothing left after skipping {skip} of {len(actions)} actions",
                                 kind="elapsed")
            self._floor = int(epoch)
            self._chunk = actions
            self._chunk_epoch = int(epoch)
            self._chunk_seq = int(observation_seq)
            self._next = int(skip)
            self._dry = None
            return Admission(True, queued=len(actions) - skip)

    def pop(self) -> BufferedAction | None:
        """The next action to execute, or ``None`` when nothing of a current epoch is buffered."""
        with self._lock:
            if self._chunk is None:
                return None
            if self._chunk_epoch < self._floor or self._next >= len(self._chunk):
                self._chunk = None
                return None
            i = self._next
            self._next += 1
            if self._next == len(self._chunk):
                self._dry = Dry(time.monotonic(), "exhausted")
            return BufferedAction(self._chunk[i], self._chunk_epoch, self._chunk_seq, i)

    def __len__(self) -> int:
        """Actions still buffered for an epoch at or above the floor."""
        with self._lock:
            if self._chunk is None or self._chunk_epoch < self._floor:
                return 0
            return len(self._chunk) - self._next
