"""``trisystem.memory``: frame-sized blocks freed behind a live small one stay resident under glibc's adjusting mmap
threshold (what grew the orchestrator over a soak), and ``release_free_memory`` hands them back."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROGRAM = r"""
import ctypes
from trisystem.memory import release_free_memory
def rss_kib():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS"))
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
libc.free(libc.malloc(450_000))  # glibc now raises its threshold above a frame's size
before = rss_kib()
frames, pins = [], []
for _ in range(200):  # 200 raw frames, each followed by a small block that stays (pinning the heap above it)
    frame = libc.malloc(450_000)
    ctypes.memset(frame, 1, 450_000)
    frames.append(frame)
    pins.append(libc.malloc(64))
for frame in frames:
    libc.free(frame)
freed = rss_kib() - before
released = release_free_memory()
print(freed, int(released), rss_kib() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_freed_frames_stay_resident_until_released() -> None:
    out = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, check=True).stdout
    freed, released, after = (int(x) for x in out.split())
    assert freed > 40_000, freed  # of the 88 MB of frames, glibc kept most resident after free
    assert released == 1
    assert after < 5_000, after  # all of it went back
