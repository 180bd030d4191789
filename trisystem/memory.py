"""A fixed mmap threshold for glibc's allocator, so that memory a frame took goes back to the system when freed.

Every process of the stack allocates and frees raw frames by the hundred kilobytes, twenty times a second, from
several threads (gRPC's, the video encoder's, the report's). glibc serves blocks above its mmap threshold
(128 KiB) with their own mapping, returned at ``free``; but after the first such block is freed it raises the
threshold to that block's size, and from then on every frame comes from the heap arenas, which fragment and are
trimmed only at their top. In a soak (``trisystem eval soak``) the orchestrator's main heap held 106 MB after 7
episodes while Python's own objects were 70 MB and flat; with the threshold fixed it held 18 MB. ``mallopt`` fixes
the threshold in the running process (and turns the adjustment off), as ``MALLOC_MMAP_THRESHOLD_=131072`` in its
environment would.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_MMAP_THRESHOLD = -3  # malloc.h
THRESHOLD_BYTES = 128 * 1024  # glibc's own starting value


def fix_mmap_threshold(threshold: int = THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes; False where the C library is not glibc (nothing done)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, threshold))
