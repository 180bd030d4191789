"""``trisystem.memory``: with the mmap threshold fixed, frame-sized blocks freed behind a live small one go back to
the system; with glibc's own adjusting threshold they stay resident (what grew the orchestrator over a soak)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROGRAM = r"""
import ctypes, sys
from trisystem.memory import fix_mmap_threshold
fixed = sys.argv[1] == "fixed" and fix_mmap_threshold()
def rss_kib():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS"))
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
libc.free(libc.malloc(450_000))  # glibc now raises its threshold above a frame's size (unless fixed)
before = rss_kib()
frames = []
for _ in range(200):  # 200 raw frames, each followed by a small block that stays (pinning the heap above it)
    frame = libc.malloc(450_000)
    ctypes.memset(frame, 1, 450_000)
    frames.append(frame)
    libc.malloc(64)
for frame in frames:
    libc.free(frame)
print(int(fixed), rss_kib() - before)
"""


def _retained_kib(mode: str) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", PROGRAM, mode], capture_output=True, text=True, check=True).stdout
    fixed, kib = out.split()
    return fixed == "1", int(kib)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_freed_frames_leave_memory_only_with_the_threshold_fixed() -> None:
    fixed, retained = _retained_kib("fixed")
    assert fixed
    assert retained < 5_000, retained  # 200 frames are 88 MB: all of it went back
    _, adjusting = _retained_kib("adjusting")
    assert adjusting > 40_000, adjusting  # glibc's default keeps most of them resident
