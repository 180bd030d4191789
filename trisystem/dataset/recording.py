"""The mark of an episode being recorded, ``meta/recording.json``, and what a recording cut short leaves behind.

``DatasetWriter`` writes the mark when an episode begins and removes it once the episode is in the metadata (or is
discarded). A mark whose writer process is gone means that writer died mid-episode: the episode's partial frames
are in files no metadata points to, and the episodes before it are whole. The reader reports it
(``LeRobotDataset.interrupted``, an ``InterruptedRecordingWarning``); the next writer deletes those files.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from trisystem.dataset.columns import remove_file, write_json_atomic

MARK_PATH = "meta/recording.json"


class InterruptedRecordingWarning(UserWarning):
    """A dataset's last recording stopped in the middle of an episode; that partial episode is not in it."""


@dataclass(frozen=True)
class Recording:
    """An episode being recorded, as its writer marked it."""

    episode_index: int
    pid: int
    host: str
    started_at: float  # UNIX seconds

    @property
    def live(self) -> bool:
        """Whether its writer still runs (a writer on another host is assumed to)."""
        if self.host != socket.gethostname():
            return True
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # another user's process
            return True
        return True

    def describe(self) -> str:
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started_at))
        return (f"the recording of episode {self.episode_index} (writer pid {self.pid} on {self.host}, begun "
                f"{started}) stopped before the episode ended: its partial frames were dropped, the "
                f"{self.episode_index} episodes before it are whole")


def mark(root: Path, episode_index: int) -> None:
    """Episode ``episode_index`` begins (written before its first frame)."""
    (root / MARK_PATH).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / MARK_PATH, asdict(Recording(episode_index, os.getpid(), socket.gethostname(),
                                                         time.time())))


def unmark(root: Path) -> None:
    """The episode is in the metadata, or discarded."""
    remove_file(root / MARK_PATH, root)


def current(root: Path) -> Recording | None:
    """The episode marked as being recorded, if any."""
    path = root / MARK_PATH
    if not path.exists():
        return None
    return Recording(**json.loads(path.read_text()))


def interrupted(root: Path) -> Recording | None:
    """The marked episode if its writer is gone (it died mid-episode), else None."""
    rec = current(root)
    return rec if rec is not None and not rec.live else None
