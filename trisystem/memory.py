"""Handing freed memory back to the system between episodes (glibc's ``malloc_trim``), and what the allocator
holds (``mallinfo2``), on every process's ``/metrics``.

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

The resident set mixes what a process holds with what its heaps keep after ``free``; ``heap_stats`` tells the two
apart, so a leak (bytes in use growing) is not mistaken for fragmentation (free bytes growing), or the other way.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector, CollectorRegistry


@functools.cache  # find_library runs ldconfig: once a process, not at every scrape
def _libc_call(name: str) -> Any:
    """glibc's function ``name``, or None off Linux or where the C library lacks it (musl, old glibc)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None


def release_free_memory() -> bool:
    """Return the allocator's free pages to the system (glibc's ``malloc_trim(0)``); False where the C library has
    no such call (nothing done)."""
    trim = _libc_call("malloc_trim")
    if trim is None:
        return False
    trim.argtypes = (ctypes.c_size_t,)
    trim.restype = ctypes.c_int
    trim(0)
    return True


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                      "fsmblks", "uordblks", "fordblks", "keepcost")]


@dataclass(frozen=True)
class HeapStats:
    """What glibc's allocator holds, over every arena: ``in_use`` the bytes handed out and not freed (heap blocks
    and blocks with a mapping of their own), ``free`` the bytes freed but kept inside the heaps. Memory kept per
    request grows ``in_use``; fragmentation grows ``free`` and the resident set, not ``in_use``."""

    in_use: int
    free: int


def heap_stats() -> HeapStats | None:
    """The allocator's figures now (glibc's ``mallinfo2``); None where the C library has no such call."""
    mallinfo2 = _libc_call("mallinfo2")
    if mallinfo2 is None:
        return None
    mallinfo2.restype = _MallInfo2
    info = mallinfo2()
    return HeapStats(in_use=info.uordblks + info.hblkhd, free=info.fordblks)


class HeapCollector(Collector):
    """``trisystem_heap_bytes{state="in_use"|"free"}`` (``heap_stats``) and ``trisystem_python_blocks`` (the
    blocks Python's own allocator has handed out, which glibc does not see), read at each scrape."""

    def __init__(self, registry: CollectorRegistry) -> None:
        registry.register(self)

    def collect(self) -> Iterator[GaugeMetricFamily]:
        stats = heap_stats()
        if stats is not None:
            heap = GaugeMetricFamily("trisystem_heap_bytes", "Bytes glibc's allocator has handed out (in_use) and "
                                     "holds freed (free), over every arena", labels=["state"])
            heap.add_metric(["in_use"], stats.in_use)
            heap.add_metric(["free"], stats.free)
            yield heap
        yield GaugeMetricFamily("trisystem_python_blocks", "Memory blocks Python's object allocator has handed "
                                "out", value=sys.getallocatedblocks())
