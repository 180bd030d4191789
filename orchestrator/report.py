"""What a person looks at after an episode: the head-camera video and the timeline PNG of ``runs/<id>/``.

- ``HeadVideoWriter`` is a ``FrameSink`` (``orchestrator.recorder``): it keeps head-camera frames at a fixed rate of
  episode time and encodes them to H.264 mp4 with PyAV on its own thread, so the orchestrator's event loop never
  waits on an encoder.
- ``write_timeline`` draws ``trace.jsonl`` in the style of the paper's Fig. 4/5: the Critic's value V_t over time with
  the subtask bands, the `<aci>` verdicts, tau_succ, the preemptions (triggers) and the Brain calls marked, and below
  it the three cadences (Brain S2, Cerebellum S1, Critic V) as event rows.
"""

from __future__ import annotations

import json
import logging
import queue
import textwrap
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trisystem.progress import ANOMALY_TOKEN, TAU_SUCC

log = logging.getLogger(__name__)

VIDEO_NAME = "head.mp4"
TIMELINE_NAME = "timeline.png"


class HeadVideoWriter:
    """Encodes head-camera frames of one episode to an mp4 (H.264, yuv420p) at ``fps`` frames per episode second.

    ``add`` never blocks: frames go through a bounded queue to the encoder thread; if the encoder falls behind,
    the newest frames are dropped (the video shows fewer, never stale or reordered, frames).
    """

    def __init__(self, path: Path, fps: float = 10.0, queue_size: int = 64) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.path = Path(path)
        self.fps = float(fps)
        self.frames_written = 0
        self.frames_dropped = 0
        self._next_t = 0.0
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False

    def add(self, t: float, frame: np.ndarray) -> None:
        """Offer one H x W x 3 uint8 RGB frame taken ``t`` seconds into the episode."""
        if self._closed or t < self._next_t - 1e-6:  # tolerance: frame times add up with rounding
            return
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"head frame must be H x W x 3 uint8, got {frame.shape} {frame.dtype}")
        self._next_t = max(self._next_t + 1.0 / self.fps, t)  # a gap in frames is not made up with a burst
        if self._thread is None:
            self._thread = threading.Thread(target=self._encode, name="head-video", daemon=True)
            self._thread.start()
        try:
            self._queue.put_nowait(np.array(frame, copy=True))
        except queue.Full:
            self.frames_dropped += 1

    def close(self) -> None:
        """Finish the file (waits for the encoder)."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        if self._error is not None:
            log.warning("head video %s incomplete: %s", self.path, self._error)

    def _encode(self) -> None:
        from trisystem.video import Mp4Writer  # only the process that writes videos pays for importing av

        writer: Mp4Writer | None = None
        try:
            while True:
                frame = self._queue.get()
                if frame is None:
                    break
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = Mp4Writer(self.path, round(self.fps), w, h, crf=23)
                writer.write(frame)
                self.frames_written += 1
        except Exception as e:  # a broken video must not take the orchestrator down
            self._error = e
        finally:
            if writer is not None:
                writer.close()


def write_video(frames: Iterable[np.ndarray], path: Path, fps: float = 10.0) -> int:
    """Encode a sequence of frames (one per ``1/fps`` s) to ``path``; returns how many were written."""
    writer = HeadVideoWriter(path, fps=fps, queue_size=1 << 20)
    for i, frame in enumerate(frames):
        writer.add(i / fps, frame)
    writer.close()
    return writer.frames_written


def read_trace(path: Path) -> list[dict[str, Any]]:
    """The records of a ``trace.jsonl``, skipping a torn last line (a run still being written)."""
    records = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


@dataclass(frozen=True)
class Band:
    """One subtask's span of the episode, from the Brain answer that set it to the next one."""

    start: float
    end: float
    subtask: str
    reason: str  # why the Brain was called: start, completed, anomaly, stagnation, chunk


def subtask_bands(records: list[dict[str, Any]]) -> list[Band]:
    """The subtask bands of a trace (the terminal subtask is a band too; it is drawn as the end mark)."""
    brain = [r for r in records if r.get("type") == "brain" and r.get("subtask")]
    end = max((r.get("t", 0.0) for r in records), default=0.0)
    bands = []
    for i, r in enumerate(brain):
        stop = brain[i + 1]["t"] if i + 1 < len(brain) else end
        bands.append(Band(float(r["t"]), float(stop), str(r["subtask"]), str(r.get("reason", ""))))
    return bands


TRIGGER_COLORS = {"anomaly": "#d62728", "completed": "#2ca02c", "stagnation": "#ff7f0e"}


def write_timeline(trace: Path, out: Path, *, title: str | None = None, tau_succ: float = TAU_SUCC,
                   terminal: str | None = None) -> Path:
    """Draw ``trace`` (a ``trace.jsonl``) to the PNG ``out`` and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    if terminal is None:
        from trisystem import vocabulary

        terminal = vocabulary.load().terminal
    records = read_trace(trace)
    verdicts = [r for r in records if r.get("type") == "verdict" and not r.get("dropped")]
    progress = [(r["t"], r["value"]) for r in verdicts if r.get("kind") == "progress" and r.get("value") is not None]
    anomalies = [r["t"] for r in verdicts if r.get("kind") == "anomaly"]
    triggers = [r for r in records if r.get("type") == "trigger"]
    brain = [r for r in records if r.get("type") == "brain"]
    chunks = [r for r in records if r.get("type") == "chunk"]
    holds = _hold_spans(records)
    bands = subtask_bands(records)
    t_end = max([r.get("t", 0.0) for r in records] + [1.0])

    fig, (ax, rows) = plt.subplots(2, 1, figsize=(14, 6.8), sharex=True, gridspec_kw={"height_ratios": [3.2, 1.3]})
    palette = plt.get_cmap("tab10")
    colors: dict[str, Any] = {}
    for b in bands:
        if b.subtask == terminal:
            continue
        color = colors.setdefault(b.subtask, palette(len(colors) % 10))
        ax.axvspan(b.start, b.end, color=color, alpha=0.14, lw=0)
        label = "\n".join(textwrap.wrap(b.subtask, 22))
        ax.text((b.start + b.end) / 2, 0.06, label, ha="center", va="bottom", fontsize=7.5, color="0.15",
                clip_on=True)
    for r in brain:
        ax.plot([r["t"]], [0.27], marker="v", color=TRIGGER_COLORS.get(str(r.get("reason")), "#9467bd"), ms=6,
                clip_on=False)
        if r.get("subtask") == terminal:
            ax.axvline(r["t"], color=TRIGGER_COLORS["completed"], ls=":", lw=1.4)
            at_end = r["t"] > 0.85 * t_end  # keep the label inside the axes
            ax.text(r["t"], 0.06, f"{terminal} " if at_end else f" {terminal}", ha="right" if at_end else "left",
                    va="bottom", fontsize=7.5, color=TRIGGER_COLORS["completed"])

    if progress:
        tv, vv = zip(*progress, strict=True)
        ax.plot(tv, vv, color="#1f77b4", lw=1.3, label="Critic value $V_t$")
    ax.axhline(tau_succ, color="0.35", ls="--", lw=0.9, label=rf"$\tau_{{succ}}$ = {tau_succ:g}")
    if anomalies:
        ax.scatter(anomalies, [0.0] * len(anomalies), marker="x", color=TRIGGER_COLORS["anomaly"], s=28, zorder=5,
                   label=f"{ANOMALY_TOKEN} verdicts")
    for tr in triggers:
        kind = str(tr.get("trigger", ""))
        color = TRIGGER_COLORS.get(kind, "0.3")
        ax.axvline(tr["t"], color=color, lw=1.6, alpha=0.9)
        text = ANOMALY_TOKEN if kind == "anomaly" else kind
        ax.text(tr["t"], -1.02, f" {text}", rotation=90, va="bottom", ha="right", fontsize=8, color=color)
    for start, stop in holds:
        ax.axvspan(start, stop, color="0.5", alpha=0.25, hatch="//", lw=0)
    ax.set_ylim(-1.05, 0.3)
    ax.set_ylabel("progress $V_t$")
    ax.grid(alpha=0.25)
    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color=c, lw=1.6, label=f"preemption: {ANOMALY_TOKEN if k == 'anomaly' else k}")
                for k, c in TRIGGER_COLORS.items() if any(t.get("trigger") == k for t in triggers)]
    handles.append(Line2D([], [], color="#9467bd", marker="v", ls="", label="Brain call"))
    if holds:
        handles.append(Patch(facecolor="0.5", alpha=0.25, hatch="//", label="robot holding (server down)"))
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.0, 1.06), fontsize=7.5, ncol=4, frameon=False)
    fig.suptitle(title or f"Tri-System timeline: {Path(trace).parent.name}", fontsize=10)

    # The three cadences of Fig. 4: S2 on events, S1 when the buffer runs low, V on every frame it can take.
    y = {"S2 Brain": 2, "S1 Cerebellum": 1, "V. Critic": 0}
    for r in brain:
        color = TRIGGER_COLORS.get(str(r.get("reason")), "#9467bd")
        latency = float(r.get("latency") or 0.0)
        rows.barh(y["S2 Brain"], max(latency, t_end / 400), left=r["t"] - latency, height=0.55, color=color)
    for r in chunks:
        latency = float(r.get("latency") or 0.0)
        color = "#8c564b" if r.get("executed", True) else "0.7"
        rows.barh(y["S1 Cerebellum"], max(latency, t_end / 600), left=r["t"] - latency, height=0.55, color=color)
    if verdicts:
        vt = [r["t"] for r in verdicts]
        vc = [TRIGGER_COLORS["anomaly"] if r.get("kind") == "anomaly" else "#1f77b4" for r in verdicts]
        rows.scatter(vt, [y["V. Critic"]] * len(vt), marker="|", s=60, c=vc, lw=0.8)
    for tr in triggers:
        rows.axvline(tr["t"], color=TRIGGER_COLORS.get(str(tr.get("trigger")), "0.3"), lw=1.0, alpha=0.7)
    rows.set_yticks(list(y.values()), list(y.keys()), fontsize=8)
    rows.set_ylim(-0.6, 2.6)
    rows.set_xlim(0, t_end)
    rows.set_xlabel("episode time (s)")
    rows.grid(axis="x", alpha=0.25)
    rows.legend(handles=[Patch(color="#9467bd", label="Brain call (start / chunk)"),
                         Patch(color="#8c564b", label="chunk executed"), Patch(color="0.7", label="chunk discarded")],
                loc="upper right", fontsize=7, ncol=3, framealpha=0.85)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _hold_spans(records: list[dict[str, Any]]) -> list[tuple[float, float]]:
    spans = []
    start: float | None = None
    end = max((r.get("t", 0.0) for r in records), default=0.0)
    for r in records:
        if r.get("type") == "hold" and start is None:
            start = float(r["t"])
        elif r.get("type") == "resume" and start is not None:
            spans.append((start, float(r["t"])))
            start = None
    if start is not None:
        spans.append((start, end))
    return spans


def report_files(run_dir: Path) -> dict[str, Path]:
    """The files of a run directory that exist: trace, summary, head video, timeline (by those names)."""
    names = {"trace": "trace.jsonl", "summary": "summary.json", "video": VIDEO_NAME, "timeline": TIMELINE_NAME}
    return {key: Path(run_dir) / name for key, name in names.items() if (Path(run_dir) / name).exists()}


def make_report(run_dir: Path) -> dict[str, Path]:
    """Write ``timeline.png`` for a finished run directory; returns its report files (``report_files``)."""
    run_dir = Path(run_dir)
    trace = run_dir / "trace.jsonl"
    if not trace.exists():
        raise FileNotFoundError(f"{run_dir} has no trace.jsonl")
    summary = run_dir / "summary.json"
    title = None
    if summary.exists():
        s = json.loads(summary.read_text())
        title = (f"{s.get('mode', '')} on {s.get('scenario', '')} seed {s.get('seed', '')}: {s.get('outcome', '')}"
                 f"  ({run_dir.name})")
    write_timeline(trace, run_dir / TIMELINE_NAME, title=title)
    return report_files(run_dir)
