"""A broken Cerebellum behind the real stack: the ``faulty`` backend cycles good, out-of-limit, over-speed, NaN and
wrong-shape chunks while the twin agent runs an episode. The server refuses NaN and wrong-shape chunks (INTERNAL,
counted on its metrics), the orchestrator holds the robot and retries, and the agent clamps every target it gets into
the joint limits and the joint speed, counting each limited action on its own metrics."""

from __future__ import annotations

import urllib.request

import numpy as np
from conftest import running_stack

from trisystem import defaults

FAULTS = "none,limits,speed,nan,shape"


def scrape(url: str, name: str, **labels: str) -> float:
    """The value of one sample of a Prometheus text page (0 when absent)."""
    text = urllib.request.urlopen(url, timeout=5).read().decode()
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith(name + "{") and all(f'{k}="{v}"' in line for k, v in labels.items()))


def test_the_robot_stays_within_its_limits_and_every_fault_is_counted(tmp_path) -> None:
    with running_stack(tmp_path, "oracle", cerebellum=("faulty", (f"faults={FAULTS}", "magnitude=10", "horizon=16")),
                       render=False, agent_metrics=True) as rt:
        episode = rt.run("ordered", time_limit_s=4.0)
        agent, config = rt.agent, rt.config
        lower, upper, step = agent.safety.lower, agent.safety.upper, agent.safety.step

        commands = np.array([t.command for t in episode.ticks], dtype=np.float32)
        assert len(commands) > 60, "the agent ran too few ticks"
        assert np.all(commands >= lower) and np.all(commands <= upper), "a command left the joint limits"
        for prev, tick in zip(episode.ticks, episode.ticks[1:], strict=False):
            if not tick.held and prev.epoch == tick.epoch:  # no reset or new layout in between
                moved = np.abs(np.asarray(tick.command, np.float64) - np.asarray(prev.command, np.float64))
                assert np.all(moved <= step), f"tick {tick.tick} moved {moved.max():.4f} rad in one period"
        runs, held = [], []
        for tick in episode.ticks:  # while nothing legal is buffered the robot holds still
            if tick.held:
                held.append(tick.command)
            elif held:
                runs.append(held)
                held = []
        assert runs and all(np.ptp(np.asarray(r), axis=0).max() == 0.0 for r in runs)

        agent_url = f"http://127.0.0.1:{agent.metrics_port}/metrics"
        assert scrape(agent_url, "trisystem_agent_actions_limited_total", limit="joint") > 0
        assert scrape(agent_url, "trisystem_agent_actions_limited_total", limit="speed") > 0
        assert scrape(agent_url, "trisystem_agent_ticks_total", outcome="held") > 0
        server_url = f"http://127.0.0.1:{config.cerebellum_port + defaults.METRICS_OFFSET}/metrics"
        assert scrape(server_url, "trisystem_server_requests_total", method="Act", code="INTERNAL") >= 2
        assert any(e["service"] == "cerebellum" for e in episode.of_type("hold")), "the orchestrator did not hold"
        errors = [e["detail"] for e in episode.of_type("rpc_error") if e["service"] == "cerebellum"]
        assert any("NaN" in d for d in errors) and any("shape" in d for d in errors), errors
