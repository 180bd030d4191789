"""The agent's own records read from outside (its ``--log`` JSON lines, ``robot_agent.records``), and the checks a
fault run makes on them.

- ``hold_figures``: every hold began within one tick of the buffer running dry: no tick started between the dry
  moment and the first held tick (``late`` counts those that did), and the delay in seconds;
- ``held_still``: every held tick repeated the command before it, unless a reset or a new episode came between;
- ``stale_actions``: no executed action was of an epoch older than one the agent already knew of by then (a flush
  or reset it had received, or a chunk it had accepted).

Times are monotonic seconds, shared by every process of the host.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot_agent.records import ChunkRecord, HoldRecord, LinkRecord, TickRecord


@dataclass
class AgentRecords:
    """The records of one agent's JSON-lines log, read as it grows (``poll``)."""

    path: Path
    ticks: list[TickRecord] = field(default_factory=list)
    chunks: list[ChunkRecord] = field(default_factory=list)
    links: list[LinkRecord] = field(default_factory=list)
    holds: list[HoldRecord] = field(default_factory=list)
    _offset: int = 0

    def poll(self) -> None:
        """Read the lines written since the last call (a line still being written waits for the next)."""
        if not self.path.exists():
            return
        with self.path.open("rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        self._offset += end
        for raw in data[:end].splitlines():
            self._add(json.loads(raw))

    def _add(self, row: dict[str, Any]) -> None:
        kind = row.pop("type")
        if kind == "tick":
            row["command"] = tuple(row["command"])
            self.ticks.append(TickRecord(**row))
        elif kind == "chunk":
            self.chunks.append(ChunkRecord(**row))
        elif kind == "link":
            self.links.append(LinkRecord(**row))
        elif kind == "hold":
            self.holds.append(HoldRecord(**row))

    def ticks_since(self, t: float) -> list[TickRecord]:
        """The ticks that started after monotonic second ``t``."""
        i = bisect.bisect_right([r.time for r in self.ticks], t)
        return self.ticks[i:]

    def first_link(self, kind: str, after: float) -> LinkRecord | None:
        """The first link record of ``kind`` after ``after``."""
        return next((r for r in self.links if r.kind == kind and r.time > after), None)


def quantiles(values: list[float], scale: float = 1.0, digits: int = 3) -> dict[str, float | int]:
    """n, p50, p99 and max of ``values`` (times ``scale``); only n when there are none."""
    if not values:
        return {"n": 0}
    v = sorted(x * scale for x in values)

    def q(p: float) -> float:
        return round(v[min(len(v) - 1, int(p * len(v)))], digits)

    return {"n": len(v), "p50": q(0.5), "p99": q(0.99), "max": round(v[-1], digits)}


def hold_figures(records: AgentRecords, period: float) -> dict[str, Any]:
    """How every hold began: by cause, how many came later than one tick after the buffer ran dry (``late``: a tick
    started between the two, or the first held tick did not follow the last executed one), and the delay from dry
    to the first held tick in milliseconds, also in control periods."""
    times = [r.time for r in records.ticks]
    late = 0
    by_cause: dict[str, int] = {}
    for hold in records.holds:
        by_cause[hold.cause] = by_cause.get(hold.cause, 0) + 1
        between = bisect.bisect_left(times, hold.hold_time) - bisect.bisect_right(times, hold.dry_time)
        if between > 0 or hold.hold_tick != hold.last_tick + 1:
            late += 1
    delays = [h.delay for h in records.holds]
    return {"holds": len(records.holds), "by_cause": by_cause, "late": late,
            "delay_ms": quantiles(delays, 1000.0, 1), "delay_periods": quantiles(delays, 1.0 / period, 2)}


def held_still(records: AgentRecords) -> dict[str, int]:
    """Held ticks, and those whose command differed from the tick before (a reset or an episode start between the
    two moves the robot on purpose, and is not counted)."""
    moves = sorted(r.time for r in records.links if r.kind in ("reset", "start"))
    held = moved = 0
    for before, tick in zip(records.ticks, records.ticks[1:], strict=False):
        if not tick.held:
            continue
        held += 1
        commanded = bisect.bisect_right(moves, tick.time) > bisect.bisect_right(moves, before.time)
        if tick.command != before.command and not commanded:
            moved += 1
    return {"held_ticks": held, "moved_while_held": moved}


def stale_actions(records: AgentRecords) -> dict[str, Any]:
    """Executed actions, and those of an epoch older than one the agent knew of when the tick started: a flush or
    reset received, or a chunk accepted, before that (each recorded after it took effect on the buffer)."""
    known = sorted([(r.time, r.epoch) for r in records.links if r.kind in ("flush", "reset")]
                   + [(c.time, c.epoch) for c in records.chunks if c.accepted])
    times = [t for t, _ in known]
    highest: list[int] = []
    for _, epoch in known:
        highest.append(max(epoch, highest[-1]) if highest else epoch)
    executed = stale = 0
    examples: list[dict[str, Any]] = []
    for tick in records.ticks:
        if tick.held:
            continue
        executed += 1
        i = bisect.bisect_left(times, tick.time)
        if i and tick.epoch < highest[i - 1]:
            stale += 1
            if len(examples) < 5:
                examples.append({"tick": tick.tick, "epoch": tick.epoch, "known": highest[i - 1]})
    return {"executed": executed, "stale": stale, "examples": examples}
