"""What one episode leaves behind: ``runs/<task id>/trace.jsonl``, ``summary.json`` and (optionally) head frames.

``trace.jsonl`` holds one JSON object per line, each with ``type`` and ``t`` (seconds since the episode started,
monotonic clock). Types: ``episode_start``, ``brain`` (reason, memory, subtask, latency), ``verdict`` (kind, value,
bin, text, epoch, subtask, seq, latency, dropped), ``trigger`` (trigger, memory, reset, subtask, epoch), ``flush``
(epoch, why), ``reset`` / ``reset_done``, ``chunk`` (epoch, subtask, seq, actions, latency, executed, reason when
discarded), ``rpc_error`` (service, method, code, detail, latency), ``hold`` / ``resume``, ``report`` (agent reports),
``twin`` (the twin's account: completed, fallen, success, sim_time, push_time), ``episode_end`` (outcome, reason). On
the simulated clock every record also carries ``tick`` and a ``clock`` record states its settings
(``orchestrator.lockstep``).

Head frames go to a ``FrameSink`` when one is given (the video writer of ``orchestrator.report``), and a
``finalize(run_dir)`` hook runs after the files are closed (``orchestrator.report.make_report``: the timeline PNG).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

log = logging.getLogger(__name__)


class FrameSink(Protocol):
    """Receives the head-camera frames of an episode, e.g. a video writer."""

    def add(self, t: float, frame: np.ndarray) -> None:
        """One H x W x 3 uint8 RGB frame at ``t`` seconds since the episode started."""

    def close(self) -> None:
        """The episode ended."""


def _clean(value: Any) -> Any:
    """JSON has no NaN / inf: write them as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


class RunRecorder:
    """Writes one episode's run directory."""

    def __init__(self, run_dir: Path, frame_sink: FrameSink | None = None,
                 finalize: Callable[[Path], object] | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.trace_path = self.run_dir / "trace.jsonl"
        self.summary_path = self.run_dir / "summary.json"
        self._trace: IO[str] | None = self.trace_path.open("w", buffering=1)  # line-buffered: readable live
        self._frames = frame_sink
        self._finalize = finalize

    def record(self, record: dict[str, Any]) -> None:
        """Append one trace record."""
        if self._trace is not None:
            self._trace.write(json.dumps(_clean(record), separators=(",", ":")) + "\n")

    def frame(self, t: float, frame: np.ndarray) -> None:
        """Keep one head-camera frame for the video, if a sink records them."""
        if self._frames is not None:
            self._frames.add(t, frame)

    def finish(self, summary: dict[str, Any]) -> None:
        """Write ``summary.json``, close the trace and the frame sink, run ``finalize`` (blocking: call it from a
        worker thread in an event loop). A failing ``finalize`` is logged, never raised: the run is recorded."""
        self.summary_path.write_text(json.dumps(_clean(summary), indent=2) + "\n")
        if self._trace is not None:
            self._trace.close()
            self._trace = None
        if self._frames is not None:
            self._frames.close()
            self._frames = None
        if self._finalize is not None:
            try:
                self._finalize(self.run_dir)
            except Exception:
                log.exception("report of %s failed", self.run_dir)
