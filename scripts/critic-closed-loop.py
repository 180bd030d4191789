"""The learned Critic in the closed loop: the stack as the launcher starts it (florence2 Critic on models/critic/tiny,
oracle Brain, scripted Cerebellum) and the in-process twin agent, over unseen episodes; one JSON line per episode
(outcome, twin success, Brain calls by reason, and for Fallen the frames from the push to the first ``<aci>``
trigger), and the totals. The closed-loop table of services/critic/learned/README.md comes from it.

    .venv/bin/python scripts/critic-closed-loop.py [--orchestrator "OPTIONS"] [--json OUT] [SCENARIO:SEED ...]

e.g. ``--orchestrator "--rearm-ticks 0 --aci-confirm 1"`` for Algorithm 1 to the letter.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.twin import scenarios  # noqa: E402
from tests.integration.conftest import running_stack  # noqa: E402

CONTROL_HZ = 20
DEFAULT = [f"fallen:{s}" for s in range(2000, 2005)] + [f"{sc}:{s}" for sc in ("ordered", "scattered", "left_cup")
                                                         for s in (2000, 2001)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episodes", nargs="*", default=DEFAULT, help="SCENARIO:SEED (default: the README's 11)")
    parser.add_argument("--orchestrator", default="", help="extra `trisystem orchestrator` options, one string")
    parser.add_argument("--time-limit", type=float, default=150.0, help="seconds of sim time per episode")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here too")
    args = parser.parse_args()
    rows = []
    home = Path(tempfile.mkdtemp(prefix="closed-loop-"))
    with running_stack(home, None, orchestrator_args=tuple(shlex.split(args.orchestrator))) as rt:
        for item in args.episodes:
            scenario, seed = item.split(":")
            push = scenarios.generate(scenario, int(seed)).push
            ep = rt.run(scenario, "tri", seed=int(seed), time_limit_s=args.time_limit)
            s = ep.summary
            row = {"scenario": scenario, "seed": int(seed), "outcome": s["outcome"], "twin_success": s["twin_success"],
                   "sim_time": round(s["sim_time_s"], 1), "brain_calls": s["brain_calls"],
                   "held_ticks": s["held_ticks"], "aci_unconfirmed_ticks": s["aci_unconfirmed_ticks"]}
            pushed_at = rt.robot.env.push_started_at if push is not None else None
            if pushed_at is not None:
                frames = [(r["sim_time"] - pushed_at) * CONTROL_HZ for r in ep.of_type("trigger")
                          if r["trigger"] == "anomaly"]
                after = [f for f in frames if f >= 0]
                row["push_to_aci_frames"] = round(after[0], 1) if after else None
                row["aci_in_half_second_before_push"] = sum(1 for f in frames if -10 <= f < 0)
            rows.append(row)
            print(json.dumps(row), flush=True)
    calls = [sum(r["brain_calls"].values()) for r in rows]
    print(json.dumps({"episodes": len(rows), "twin_success": sum(bool(r["twin_success"]) for r in rows),
                      "brain_calls": sum(calls), "median_brain_calls": sorted(calls)[len(calls) // 2]}))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
