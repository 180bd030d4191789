"""``trisystem eval soak``: many back-to-back episodes through one ``trisystem up``, and what every process of the
stack holds after each.

The stack runs with ``trisystem up``'s own backends unless named (the learned Critic when committed), one twin agent,
the wall clock, on free loopback ports. Episodes cycle through the scenarios with seeds of their own. After each
episode (its run folder complete) every process is sampled (``proc_stats``): ``trisystem up`` itself, the three
model servers, the orchestrator and the agent. A row per episode goes to ``<home>/soak.jsonl`` as it lands.

Figures (``soak_figures``): per process and quantity (resident memory, the anonymous part of it, open files,
threads) the value at the baseline episode and at the last, the growth between them in percent, the growth between
the mean of the first cycle of scenarios from the baseline on and the mean of the last cycle, and the growth the
least-squares line through every episode from the baseline on gives over the same span. A process's memory after an
episode depends on which scenario it was (the orchestrator's by up to 12 %: Scattered highest, Left cup lowest), and
episodes 5 and 50 are not the same scenario, so the point figure alone would report a scenario as growth. A leak
shows in the cycle means and the line alike; a quantity is over the limit when both are. Memory before the
baseline is start-up: caches, lazy imports, the allocator reaching its working set. A process the supervisor
restarted has a new pid; its figures then start at the restart, and the restart is counted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trisystem.evaluation.proc_stats import sample
from trisystem.evaluation.up_process import (
    UpProcess,
    add_backend_arguments,
    backend_flags,
    emit_figures,
    harness_home,
    start_up,
)
from trisystem.launcher import StackConfig, StackError
from trisystem.run import start_task, wait_task

SCENARIOS = ("ordered", "scattered", "left_cup", "fallen")
QUANTITIES = ("rss_kib", "anon_kib", "open_files", "threads")
GROWTH_LIMIT_PCT = 5.0


@dataclass(frozen=True)
class SoakConfig:
    """How many episodes, on which stack. Seconds unless named otherwise."""

    home: Path
    episodes: int = 50
    baseline: int = 5  # growth counts from this episode (1-based) to the last
    seed: int = 3000  # episode i runs seed + i (no trainer or evaluation uses these)
    backends: tuple[str, ...] = ()  # ``trisystem up`` flags, e.g. ("--critic-backend", "oracle"); () its defaults
    time_limit_s: float = 180.0
    ready_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if not 1 <= self.baseline < self.episodes:
            raise ValueError(f"need 1 <= baseline < episodes, got baseline {self.baseline}, episodes "
                             f"{self.episodes}")


def _snapshot(up: UpProcess) -> dict[str, dict[str, Any]]:
    """Every process of the stack now: ``up`` and each child it reported."""
    out: dict[str, dict[str, Any]] = {}
    for name, pid in up.processes().items():
        try:
            out[name] = sample(pid).__dict__
        except ProcessLookupError:
            out[name] = {"pid": pid, "gone": True}
    return out


def _run(config: SoakConfig, up: UpProcess, stack: StackConfig, token: str, log: Path,
         rows: list[dict[str, Any]]) -> None:
    """The episodes, each one's row appended to ``rows`` and ``log`` as it lands."""
    t0 = time.monotonic()
    for i in range(config.episodes):
        scenario, seed = SCENARIOS[i % len(SCENARIOS)], config.seed + i
        started = time.monotonic()
        task_id = start_task(stack, token, scenario=scenario, mode="tri", seed=seed,
                             time_limit_s=config.time_limit_s)
        task = wait_task(stack, task_id, timeout_s=config.time_limit_s + 120)
        if task.get("run_dir"):  # summary.json comes last: the episode's files are all written
            summary = Path(task["run_dir"]) / "summary.json"
            deadline = time.monotonic() + 60
            while not summary.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
        row = {"episode": i + 1, "scenario": scenario, "seed": seed, "state": task["state"],
               "twin_success": task.get("twin_success"), "seconds": round(time.monotonic() - started, 1),
               "processes": _snapshot(up)}
        rows.append(row)
        with log.open("a") as f:
            f.write(json.dumps(row) + "\n")
        spent = time.monotonic() - t0
        eta = spent / (i + 1) * (config.episodes - i - 1)
        rss = sum(p.get("rss_kib", 0) for p in row["processes"].values()) / 1024
        print(f"soak {i + 1}/{config.episodes} {scenario} seed {seed}: {task['state']} in {row['seconds']} s; "
              f"stack RSS {rss:.0f} MiB; ETA {eta / 60:.1f} min", file=sys.stderr, flush=True)


def _trend_growth(values: list[float]) -> float:
    """The growth, in percent of its start, of the least-squares line through ``values`` over their span."""
    n = len(values)
    xs = range(n)
    mx, my = (n - 1) / 2, sum(values) / n
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, values, strict=True)) / sum((x - mx) ** 2 for x in xs)
    start = my - slope * mx
    return 100.0 * slope * (n - 1) / start if start else 0.0


def _cycle_growth(values: list[float], cycle: int) -> float | None:
    """The growth, in percent, from the mean of the first ``cycle`` values to the mean of the last ``cycle``; None
    with fewer than two cycles."""
    if len(values) < 2 * cycle:
        return None
    first, last = sum(values[:cycle]) / cycle, sum(values[-cycle:]) / cycle
    return 100.0 * (last - first) / first if first else 0.0


def soak_figures(rows: list[dict[str, Any]], baseline: int, cycle: int = len(SCENARIOS)) -> dict[str, Any]:
    """Per process and quantity: at the baseline episode, at the last, the growth between them, between the first
    and last ``cycle`` episodes' means and along the fitted line (percent), and the process's restarts;
    ``over_limit`` lists each quantity whose cycle growth (the point growth with fewer than two cycles) and line
    growth are both above 5 %."""
    names = sorted({name for row in rows for name in row["processes"]})
    per_process: dict[str, Any] = {}
    over: list[str] = []
    for name in names:
        seen = [(row["episode"], row["processes"].get(name, {})) for row in rows]
        pids = [p.get("pid") for _, p in seen if p.get("pid") is not None]
        restarts = sum(a != b for a, b in zip(pids, pids[1:], strict=False))
        last_pid = pids[-1] if pids else None
        span = [(ep, p) for ep, p in seen if ep >= baseline and p.get("pid") == last_pid and not p.get("gone")]
        figures: dict[str, Any] = {"pid": last_pid, "restarts": restarts, "from_episode": span[0][0] if span else None}
        for q in QUANTITIES:
            values = [float(p[q]) for _, p in span]
            if len(values) < 2:
                figures[q] = {"n": len(values)}
                continue
            point = 100.0 * (values[-1] - values[0]) / values[0] if values[0] else 0.0
            cycled = _cycle_growth(values, cycle)
            trend = _trend_growth(values)
            figures[q] = {"first": values[0], "last": values[-1], "max": max(values), "growth_pct": round(point, 2),
                          "cycle_growth_pct": None if cycled is None else round(cycled, 2),
                          "trend_growth_pct": round(trend, 2)}
            if (point if cycled is None else cycled) > GROWTH_LIMIT_PCT and trend > GROWTH_LIMIT_PCT:
                over.append(f"{name} {q}")
        per_process[name] = figures
    outcomes: dict[str, int] = {}
    for row in rows:
        outcomes[row["state"]] = outcomes.get(row["state"], 0) + 1
    return {"episodes": len(rows), "baseline_episode": baseline, "outcomes": outcomes,
            "twin_successes": sum(bool(r["twin_success"]) for r in rows), "processes": per_process,
            "cycle_episodes": cycle, "growth_limit_pct": GROWTH_LIMIT_PCT, "over_limit": over}


def run_soak(config: SoakConfig) -> dict[str, Any]:
    """Run the episodes of ``config`` through one ``trisystem up``; the figures (module doc)."""
    log = config.home / "soak.jsonl"
    t0 = time.monotonic()
    config.home.mkdir(parents=True, exist_ok=True)
    log.write_text("")
    up, stack, token = start_up(config.home, list(config.backends), ready_timeout_s=config.ready_timeout_s)
    error = None
    rows: list[dict[str, Any]] = []
    try:
        _run(config, up, stack, token, log, rows)
    except StackError as e:  # the rows so far still make figures, with what stopped the run
        error = str(e)
    finally:
        left_behind = up.stop()
        (config.home / "up.log").write_text(up.output() + "\n")
    backends = next((line.text for line in up.lines if "processes ready in" in line.text), "")
    figures = soak_figures(rows, config.baseline) if len(rows) > config.baseline else {"episodes": len(rows)}
    return {**figures, "clock": "wall", "stack": backends.removeprefix("trisystem: "),
            "seconds": round(time.monotonic() - t0, 1), "left_behind": left_behind, "error": error, "log": str(log),
            "rows": rows}


def _soak(args: argparse.Namespace) -> int:
    home = harness_home(args, "soak")
    backends = backend_flags(args)
    config = SoakConfig(home=home, episodes=args.episodes, baseline=args.baseline, seed=args.seed,
                        backends=backends)
    print(f"trisystem eval soak: {config.episodes} episodes through one stack; logs and runs in {home}",
          file=sys.stderr, flush=True)
    figures = run_soak(config)
    emit_figures(figures, args.json, not_printed=("rows",))
    return 0 if figures.get("error") is None else 1


def register_soak(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``eval soak`` command."""
    s = sub.add_parser("soak", help="back-to-back episodes through one `trisystem up`; every process's memory, "
                       "open files and threads after each, and their growth (JSON)")
    s.add_argument("--episodes", type=int, default=50)
    s.add_argument("--baseline", type=int, default=5, help="growth counts from this episode on (default %(default)s)")
    s.add_argument("--seed", type=int, default=3000, help="episode i runs this seed + i")
    add_backend_arguments(s)
    s.add_argument("--home", default=None, help="where the stack's logs and runs go (default: a new temporary "
                   "directory)")
    s.add_argument("--json", type=Path, default=None, help="also write the figures here")
    s.set_defaults(func=_soak)
