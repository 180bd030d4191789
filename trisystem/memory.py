"""Handing freed memory back to the system between episodes (glibc's ``malloc_trim``).

Every process that moves frames allocates and frees raw frames by the hundred kilobytes, twenty times a second, from
several threads (gRPC's, the video encoder's, the report's). glibc serves blocks above its mmap threshold with their
own mapping, returned at ``free``; but after the first such block is freed it raises the threshold to that block's
size, and from then on frames come from the heap arenas, which fragment and are trimmed only at their top. In a
soak (``trisystem eval soak``) the orchestrator's main heap held 106 MB after 7 episodes while Python's own objects
were 70 MB and flat.

Fixing the threshold (``mallopt(M_MMAP_THRESHOLD)``) stopped that, but a mapping and its page faults for every frame
made a 450 kB round trip on loopback 2.3 times slower (2.3-2.7 ms -> 6.0-6.3 ms, ``make bench`` transport). So the
orchestrator and the agent keep glibc's fast path and call ``malloc_trim(0)`` once an episode, which returns every
free page of every arena, also from the middle of a heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys


def release_free_memory() -> bool:
    """Return the allocator's free pages to the system (glibc's ``malloc_trim(0)``); False where the C library has
    no such call (nothing done)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # musl and others have no malloc_trim
        return False
    trim.argtypes = (ctypes.c_size_t,)
    trim.restype = ctypes.c_int
    trim(0)
    return True
