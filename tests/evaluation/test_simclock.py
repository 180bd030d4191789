"""The simulated clock: one Fallen episode through the real stack (oracle Brain and Critic, scripted Cerebellum,
lockstep twin agent) twice on one stack, the second while busy loops load every core; the records that must
repeat (``measures.lockstep_trace``: Brain calls with reasons and ticks, epochs, chunk requests, verdicts by tick,
the twin's account by tick) are equal."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from pathlib import Path

from trisystem.evaluation.measures import flush_after_push, lockstep_trace, read_trace
from trisystem.launcher import Stack, StackConfig, free_ports
from trisystem.run import start_task, wait_task

SEED = 9024  # a Fallen layout whose push comes at 2.0 s, the earliest: a short episode holds an <aci> preemption
LIMIT_S = 2.6


def _episode(config: StackConfig, token: str) -> tuple[list[dict], dict]:
    task = start_task(config, token, scenario="fallen", mode="tri", seed=SEED, time_limit_s=LIMIT_S)
    run_dir = Path(wait_task(config, task, timeout_s=120)["run_dir"])
    return read_trace(run_dir), json.loads((run_dir / "summary.json").read_text())


def test_one_episode_twice_under_load_gives_the_same_trace(tmp_path: Path) -> None:
    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                         critic_port=critic, brain_backend="oracle", cerebellum_backend="scripted",
                         critic_backend="oracle", robot_id="sim-0", clock="sim", home=tmp_path,
                         orchestrator_args=("--no-report",))
    token = secrets.token_urlsafe(24)
    with Stack(config, token) as stack:
        stack.start()
        stack.wait_ready()
        quiet, quiet_summary = _episode(config, token)
        load = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(min(8, 2 * (os.cpu_count() or 2)))]
        try:
            loaded, loaded_summary = _episode(config, token)
        finally:
            for p in load:
                p.kill()
                p.wait()
    assert quiet_summary["clock"] == "sim" and quiet_summary["ticks"] == round(LIMIT_S * 20)
    assert quiet_summary["outcome"] == "timeout" and quiet_summary["preemptions"] == {"anomaly": 1}
    assert flush_after_push(quiet, 20.0) is not None
    assert loaded_summary["final_epoch"] > quiet_summary["final_epoch"]  # the second episode's epochs continue
    assert lockstep_trace(quiet) == lockstep_trace(loaded)
    assert [r["type"] for r in quiet if r["type"] == "verdict"] and len(lockstep_trace(quiet)) > 50
