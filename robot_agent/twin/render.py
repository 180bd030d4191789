"""Render one expert episode for a person to look at: an mp4 of the three cameras and a PNG contact sheet.

The mp4 tiles the cameras side by side (head camera first) above a caption bar with the time and the subtask in
progress. It is streamed frame by frame while the episode runs. The contact sheet is made afterwards by decoding
the mp4 again and taking evenly spaced head-camera frames, each captioned with the ground-truth subtask and time.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import av
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from trisystem.video import Mp4Writer

if TYPE_CHECKING:
    from robot_agent.twin.episode import EpisodeConfig

os.environ.setdefault("MUJOCO_GL", "egl")

CAPTION_HEIGHT = 40
_CAPTION_BG = (20, 20, 20)
_TEXT = (255, 255, 255)
_ALERT = (255, 90, 70)


@dataclass(frozen=True)
class RenderResult:
    """Where the episode's pictures went, and how it ended."""

    video: Path
    contact_sheet: Path
    frames: int
    success: bool


def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def caption_frame(images: list[np.ndarray], text: str, alert: bool = False) -> np.ndarray:
    """Tile camera frames horizontally and add a caption bar below (even width and height for yuv420p)."""
    tiled = np.concatenate(images, axis=1)
    h, w = tiled.shape[:2]
    canvas = Image.new("RGB", (w + w % 2, h + CAPTION_HEIGHT), _CAPTION_BG)
    canvas.paste(Image.fromarray(tiled), (0, 0))
    ImageDraw.Draw(canvas).text((8, h + 10), text, fill=_ALERT if alert else _TEXT, font=_font(16))
    return np.asarray(canvas)


def _decode_head_frames(video: Path, indices: set[int], head_size: int) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        for i, frame in enumerate(container.decode(stream)):
            if i in indices:
                out[i] = frame.to_ndarray(format="rgb24")[:head_size, :head_size]
            if len(out) == len(indices):
                break
    return out


def contact_sheet(video: Path, out: Path, labels: list[str], anomalies: list[bool], fps: float, head_size: int,
                  cells: int = 24, columns: int = 6, title: str = "") -> Path:
    """A grid of ``cells`` evenly spaced head-camera frames from ``video``, each captioned with its time, frame
    number and subtask (red where the frame is anomalous), under an optional title line."""
    n = len(labels)
    if n == 0:
        raise ValueError("episode has no frames")
    if len(anomalies) != n:
        raise ValueError(f"{len(anomalies)} anomaly flags for {n} labels")
    picks = sorted({round(i * (n - 1) / max(cells - 1, 1)) for i in range(min(cells, n))})
    frames = _decode_head_frames(video, set(picks), head_size)
    missing = sorted(set(picks) - set(frames))
    if missing:
        raise ValueError(f"{video} has fewer frames than the {n} labels (missing {missing[:3]}...)")
    columns = min(columns, len(picks))
    rows = -(-len(picks) // columns)
    gap, label_h, title_h = 4, 34, 28 if title else 0
    cell_w, cell_h = head_size + gap, head_size + label_h
    sheet = Image.new("RGB", (columns * cell_w + gap, title_h + rows * cell_h + gap), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((gap + 2, 6), title, fill=(0, 0, 0), font=_font(15))
    font = _font(11)
    for k, i in enumerate(picks):
        x, y = gap + (k % columns) * cell_w, title_h + gap + (k // columns) * cell_h
        sheet.paste(Image.fromarray(frames[i]), (x, y))
        colour = _ALERT if anomalies[i] else (0, 0, 0)
        draw.text((x + 2, y + head_size + 2), f"t={i / fps:5.2f}s  frame {i}", fill=colour, font=font)
        draw.text((x + 2, y + head_size + 17), labels[i] or "(no subtask)", fill=colour, font=font)
    sheet.save(out)
    return out


def render_episode(scenario: str, seed: int, out_dir: str | Path, fault_rate: float = 0.0, cells: int = 24,
                   config: EpisodeConfig | None = None) -> RenderResult:
    """Run one expert episode with rendering on and write ``<scenario>_seed<seed>.mp4`` and ``..._sheet.png``."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig
    from robot_agent.twin.episode import EpisodeConfig, FaultConfig, run_expert_episode

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{scenario}_seed{seed}"
    video_path = out_dir / f"{stem}.mp4"
    env = TablewareEnv(TwinConfig(render=True))
    size = env.spec.image_size
    cams = tuple(env.spec.cameras)
    fps = env.spec.control_hz
    width = size * len(cams)
    mp4 = Mp4Writer(video_path, int(fps), width + width % 2, size + CAPTION_HEIGHT)
    faults = FaultConfig(rate=fault_rate) if fault_rate > 0 else None

    def on_step(step) -> None:
        fallen = ", ".join(step.truth.fallen_objects)
        text = f"t={step.timestamp:6.2f}s  {step.subtask}"
        if step.fault:
            text += f"   fault: {step.fault}"
        if fallen:
            text += f"   fallen: {fallen}"
        mp4.write(caption_frame([step.images[c] for c in cams], text, alert=bool(step.fault or fallen)))

    try:
        result = run_expert_episode(env, scenario, seed, faults=faults, on_step=on_step,
                                    config=config or EpisodeConfig())
    finally:
        mp4.close()
        env.close()
    outcome = "success" if result.success else "FAILED"
    title = f"{scenario}, seed {seed}: {outcome}, {mp4.frames} frames ({mp4.frames / fps:.1f} s)"
    sheet = contact_sheet(video_path, out_dir / f"{stem}_sheet.png", list(result.subtasks),
                          [bool(a) for a in result.anomaly], fps, size, cells=cells, title=title)
    return RenderResult(video=video_path, contact_sheet=sheet, frames=mp4.frames, success=bool(result.success))
