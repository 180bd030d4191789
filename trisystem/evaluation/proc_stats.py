"""What a process holds and has spent, read from ``/proc`` (Linux): resident memory, open files, threads and CPU
seconds. ``trisystem eval soak`` samples every process of a stack after each episode; ``trisystem eval load``
charges the orchestrator's CPU to the frames it handled.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class ProcSample:
    """One process at one moment. ``rss_kib``, ``anon_kib`` (the resident memory no file backs: the heaps) and
    ``threads`` from ``status``, ``open_files`` the entries of ``fd``, ``cpu_s`` user plus system time from
    ``stat``."""

    pid: int
    rss_kib: int
    anon_kib: int
    open_files: int
    threads: int
    cpu_s: float


def sample(pid: int) -> ProcSample:
    """The figures of ``pid`` now; ``ProcessLookupError`` if it is gone."""
    proc = Path(f"/proc/{pid}")
    try:
        status = dict(line.split(":", 1) for line in (proc / "status").read_text().splitlines() if ":" in line)
        fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        open_files = len(os.listdir(proc / "fd"))
        rss_kib = int(status["VmRSS"].split()[0])
        anon_kib = int(status["RssAnon"].split()[0])
    except (FileNotFoundError, KeyError) as e:  # gone, or a zombie (no memory left to report)
        raise ProcessLookupError(f"no process {pid}") from e
    # Fields after the command's closing parenthesis start at field 3 (state); utime and stime are fields 14, 15.
    cpu = (int(fields[11]) + int(fields[12])) / _TICKS
    return ProcSample(pid=pid, rss_kib=rss_kib, anon_kib=anon_kib, open_files=open_files,
                      threads=int(status["Threads"]), cpu_s=cpu)
