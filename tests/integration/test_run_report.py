"""The run folder's report: the head-camera video (PyAV) and the timeline PNG drawn from trace.jsonl."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest

from orchestrator.report import HeadVideoWriter, make_report, read_trace, subtask_bands, write_video
from trisystem import vocabulary

VOCAB = vocabulary.load()


def _trace(path: Path) -> Path:
    goals = [s.text for s in VOCAB.subtasks if not s.recovery]
    recovery = next(s.text for s in VOCAB.subtasks if s.recovery)
    rec = [{"type": "episode_start", "t": 0.0},
           {"type": "brain", "t": 0.2, "reason": "start", "subtask": goals[0], "latency": 0.1}]
    rec += [{"type": "verdict", "t": 0.3 + 0.05 * i, "kind": "progress", "value": -1 + i / 100, "epoch": 0}
            for i in range(80)]
    rec += [{"type": "verdict", "t": 4.4, "kind": "anomaly", "value": None, "epoch": 0},
            {"type": "trigger", "t": 4.41, "trigger": "anomaly", "memory": VOCAB.memory_accident},
            {"type": "flush", "t": 4.41, "epoch": 1},
            {"type": "brain", "t": 4.5, "reason": "anomaly", "subtask": recovery, "latency": 0.1},
            {"type": "chunk", "t": 4.6, "epoch": 1, "latency": 0.05, "executed": True},
            {"type": "chunk", "t": 4.7, "epoch": 0, "latency": 0.3, "executed": False, "reason": "stale epoch"},
            {"type": "hold", "t": 6.0, "service": "critic"}, {"type": "resume", "t": 7.0, "service": "critic"},
            {"type": "trigger", "t": 8.0, "trigger": "completed", "memory": VOCAB.completed(recovery)},
            {"type": "brain", "t": 8.1, "reason": "completed", "subtask": VOCAB.terminal, "latency": 0.1},
            {"type": "episode_end", "t": 8.2, "outcome": "succeeded"}]
    path.write_text("\n".join(json.dumps(r) for r in rec) + "\n{\"type\": \"verd")  # a torn last line
    return path


def test_timeline_png_from_trace(tmp_path: Path) -> None:
    _trace(tmp_path / "trace.jsonl")
    (tmp_path / "summary.json").write_text(json.dumps({"mode": "tri", "scenario": "fallen", "seed": 0,
                                                       "outcome": "succeeded"}))
    files = make_report(tmp_path)
    png = files["timeline"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert set(files) == {"trace", "summary", "timeline"}


def test_trace_reading_and_bands(tmp_path: Path) -> None:
    records = read_trace(_trace(tmp_path / "trace.jsonl"))
    assert records[-1]["type"] == "episode_end"  # the torn line is skipped
    bands = subtask_bands(records)
    assert [b.reason for b in bands] == ["start", "anomaly", "completed"]
    assert bands[0].end == pytest.approx(4.5) and bands[-1].subtask == VOCAB.terminal


def test_head_video_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [np.full((224, 224, 3), 10 * i, dtype=np.uint8) for i in range(12)]
    writer = HeadVideoWriter(tmp_path / "head.mp4", fps=10)
    for i in range(40):  # 20 Hz frames, kept at 10 per episode second
        writer.add(i * 0.05, frames[i % 12] if i % 2 == 0 else rng.integers(0, 255, (224, 224, 3), np.uint8))
    writer.close()
    assert writer.frames_written == 20 and writer.frames_dropped == 0
    with av.open(str(tmp_path / "head.mp4")) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 20 and decoded[0].shape == (224, 224, 3)
    assert abs(int(decoded[1].mean()) - 20) <= 3  # the second kept frame is frames[2]


def test_video_helpers_and_bad_frames(tmp_path: Path) -> None:
    assert write_video([np.zeros((31, 40, 3), np.uint8)] * 5, tmp_path / "odd.mp4", fps=5) == 5  # odd size cropped
    with pytest.raises(ValueError, match="H x W x 3 uint8"):
        HeadVideoWriter(tmp_path / "x.mp4").add(0.0, np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError, match="fps"):
        HeadVideoWriter(tmp_path / "x.mp4", fps=0)
