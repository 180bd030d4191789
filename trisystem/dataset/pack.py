"""Packing a writer's per-episode files into the LeRobot v3.0 layout's shared files, without a moment in which the
metadata points at a file that is not whole.

While it records, ``DatasetWriter`` gives every episode its own data file and video files (its *segments*) and
commits the metadata after each episode, so a writer killed at any moment leaves every finished episode readable.
On ``close`` it packs consecutive episodes into files up to the configured sizes: parquet tables concatenated, mp4
streams copied packet by packet (no re-encoding; every segment starts on a keyframe). The packs are written under
new file indices, the metadata is switched to them, the segments are deleted, and the packs take the first indices
(a hard link, a second switch, then the temporary name goes). A crash in between leaves only files no metadata
points to, which the next writer deletes (``unreferenced_files``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import pyarrow as pa
import pyarrow.parquet as pq

from trisystem.dataset.columns import DATA_PATH, VIDEO_PATH, DatasetConfig, chunk_file, video_key

Row = dict[str, Any]


def data_path(root: Path, n: int, config: DatasetConfig) -> Path:
    """The data file of file number ``n`` (chunk and file index from ``n``)."""
    chunk, file = chunk_file(n, config.chunks_size)
    return root / DATA_PATH.format(chunk_index=chunk, file_index=file)


def video_path(root: Path, camera: str, n: int, config: DatasetConfig) -> Path:
    """The video file of ``camera`` of file number ``n``."""
    chunk, file = chunk_file(n, config.chunks_size)
    return root / VIDEO_PATH.format(video_key=video_key(camera), chunk_index=chunk, file_index=file)


def point_data(row: Row, n: int, config: DatasetConfig) -> None:
    row["data/chunk_index"], row["data/file_index"] = chunk_file(n, config.chunks_size)


def point_videos(row: Row, n: int, first_frame: int, config: DatasetConfig) -> None:
    """Point an episode's videos at file number ``n``, where its frames start at ``first_frame``."""
    chunk, file = chunk_file(n, config.chunks_size)
    for cam in config.cameras:
        key = video_key(cam)
        row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"] = chunk, file
        row[f"videos/{key}/from_timestamp"] = first_frame / config.fps
        row[f"videos/{key}/to_timestamp"] = (first_frame + row["length"]) / config.fps


def groups(sizes: Sequence[int], limit_bytes: float) -> list[list[int]]:
    """Consecutive indices into ``sizes`` grouped while a group's total stays within ``limit_bytes`` (a group holds
    at least one)."""
    out: list[list[int]] = []
    total = 0.0
    for i, size in enumerate(sizes):
        if out and total + size <= limit_bytes:
            out[-1].append(i)
            total += size
        else:
            out.append([i])
            total = size
    return out


def concat_mp4(sources: Sequence[Path], dest: Path, fps: int) -> None:
    """The video streams of ``sources`` one after the other in ``dest``, packets copied (same encoder settings)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(sources[0])) as first:
        template = first.streams.video[0]
        extradata, time_base = bytes(template.codec_context.extradata or b""), template.time_base
        assert time_base is not None
        per_frame = 1 / (Fraction(fps) * time_base)  # pts units
        with av.open(str(dest), mode="w") as out:
            stream = out.add_stream_from_template(template)
            offset = 0
            for source in sources:
                with av.open(str(source)) as container:
                    video = container.streams.video[0]
                    if bytes(video.codec_context.extradata or b"") != extradata or video.time_base != time_base:
                        raise ValueError(f"{source}: encoded with other settings than {sources[0]}; cannot pack")
                    frames = 0
                    for packet in container.demux(video):
                        if packet.dts is None:  # the demuxer's end-of-stream marker
                            continue
                        packet.pts += offset
                        packet.dts += offset
                        packet.stream = stream
                        out.mux(packet)
                        frames += 1
                    offset += int(frames * per_frame)


def pack(root: Path, rows: list[Row], first_data: int, first_video: int, config: DatasetConfig,
         commit: Callable[[], None]) -> None:
    """Pack the segments of ``rows`` (episode ``i`` of them in file numbers ``first_data + i`` and
    ``first_video + i``), updating the rows and calling ``commit`` to write the metadata at each switch."""
    k = len(rows)
    data_groups = groups([data_path(root, first_data + i, config).stat().st_size for i in range(k)],
                         config.data_files_size_in_mb * 2**20)
    video_groups = groups([max(video_path(root, c, first_video + i, config).stat().st_size for c in config.cameras)
                           for i in range(k)], config.video_files_size_in_mb * 2**20)
    if len(data_groups) == len(video_groups) == k:  # one episode per file: the segments are the packs
        return
    data_pack = {i: j for j, members in enumerate(data_groups) for i in members}
    video_pack: dict[int, tuple[int, int]] = {}  # episode -> (its pack, its first frame in the pack)
    for j, members in enumerate(video_groups):
        frame = 0
        for i in members:
            video_pack[i] = (j, frame)
            frame += rows[i]["length"]

    def point(data_base: int, video_base: int) -> None:
        for i, row in enumerate(rows):
            point_data(row, data_base + data_pack[i], config)
            j, frame = video_pack[i]
            point_videos(row, video_base + j, frame, config)

    files: list[tuple[list[Path], Path, Path]] = []  # (segments, temporary pack, final pack)
    for j, members in enumerate(data_groups):
        files.append(([data_path(root, first_data + i, config) for i in members],
                      data_path(root, first_data + k + j, config), data_path(root, first_data + j, config)))
    for j, members in enumerate(video_groups):
        files += [([video_path(root, cam, first_video + i, config) for i in members],
                   video_path(root, cam, first_video + k + j, config), video_path(root, cam, first_video + j, config))
                  for cam in config.cameras]
    for segments, temporary, _ in files:
        if len(segments) == 1:
            _link(segments[0], temporary)
        elif temporary.suffix == ".mp4":
            concat_mp4(segments, temporary, config.fps)
        else:
            pq.write_table(pa.concat_tables([pq.read_table(s) for s in segments]), temporary)
    point(first_data + k, first_video + k)
    commit()
    for segments, _, _ in files:
        for segment in segments:
            segment.unlink()
    for _, temporary, final in files:
        _link(temporary, final)
    point(first_data, first_video)
    commit()
    for _, temporary, _ in files:
        temporary.unlink()


def _link(source: Path, dest: Path) -> None:
    """``dest`` becomes another name of ``source`` (a copy where the file system has no hard links)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.unlink(missing_ok=True)
    try:
        os.link(source, dest)
    except OSError:
        shutil.copyfile(source, dest)


def unreferenced_files(root: Path, rows: Sequence[Row], config: DatasetConfig) -> list[Path]:
    """Data and video files of the layout that no episode points to: what an interrupted writer left."""
    wanted = set()
    for row in rows:
        wanted.add(data_path(root, row["data/chunk_index"] * config.chunks_size + row["data/file_index"], config))
        for cam in config.cameras:
            key = video_key(cam)
            n = row[f"videos/{key}/chunk_index"] * config.chunks_size + row[f"videos/{key}/file_index"]
            wanted.add(video_path(root, cam, n, config))
    present = [*root.glob("data/chunk-*/file-*.parquet"),
               *(p for cam in config.cameras for p in root.glob(f"videos/{video_key(cam)}/chunk-*/file-*.mp4"))]
    return sorted(p for p in present if p not in wanted)
