"""``trisystem.memory``: frame-sized blocks freed behind a live small one stay resident under glibc's adjusting mmap
threshold (what grew the orchestrator over a soak), ``release_free_memory`` hands them back, and ``heap_stats`` tells
blocks in use from blocks freed but kept."""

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
# glibc now raises its threshold above a frame's size: freeing a mapped block does. Primed with 450 kB after these
# imports, the frames were mapped all the same (their RSS went back at free); 4 MB is above any chunk left free.
libc.free(libc.malloc(4_000_000))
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


HEAP_PROGRAM = r"""
import ctypes
from prometheus_client import CollectorRegistry, generate_latest
from trisystem.memory import HeapCollector, heap_stats
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
libc.free(libc.malloc(4_000_000))  # mapped, and freed: the threshold rises above a frame's size
start = heap_stats()
frames = [libc.malloc(450_000) for _ in range(200)]
held = heap_stats()
for frame in frames[::2]:  # every other one: each freed block lies between two live ones
    libc.free(frame)
half = heap_stats()
registry = CollectorRegistry()
HeapCollector(registry)
text = generate_latest(registry).decode()
print(held.in_use - start.in_use, half.in_use - start.in_use, half.free - start.free,
      int('trisystem_heap_bytes{state="in_use"}' in text and "trisystem_python_blocks " in text))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_heap_stats_tell_blocks_in_use_from_blocks_freed_but_kept() -> None:
    out = subprocess.run([sys.executable, "-c", HEAP_PROGRAM], capture_output=True, text=True, check=True).stdout
    held, half_held, kept_free, exposed = (int(x) for x in out.split())
    assert 89_000_000 < held < 92_000_000, held  # 200 blocks of 450 kB in use
    assert 44_000_000 < half_held < 46_500_000, half_held  # 100 freed: no longer in use ...
    assert kept_free > 44_000_000, kept_free  # ... but kept by the allocator (the resident set still holds them)
    assert exposed == 1
