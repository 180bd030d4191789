"""The per-episode measures read from a trace, and the part of a simulated-clock trace that must repeat."""

from __future__ import annotations

import pytest

from trisystem import vocabulary
from trisystem.evaluation.measures import ended_by, flush_after_push, idle_plans, lockstep_trace, oscillations

V = vocabulary.load()
G = [s.text for s in V.subtasks]  # large bowl, small bowl, cup, right the fallen cup


def twin(completed: list[str], fallen: list[str] = (), success: bool = False, **more: object) -> dict:
    return {"type": "twin", "completed": completed, "fallen": list(fallen), "success": success, **more}


def brain(subtask: str) -> dict:
    return {"type": "brain", "subtask": subtask}


def test_oscillations_are_switches_no_completion_or_accident_explains() -> None:
    trace = [twin([]), brain(G[0]), brain(G[1]),  # switched before the large bowl was placed: 1
             brain(G[0]), twin([G[0]]), brain(G[1]),  # back (2), then explained by the completion
             twin([G[0]], ["cup_a"]), brain(G[3]), twin([G[0]]), brain(G[1]),  # the fall, then righted: explained
             twin([G[0], G[1], G[2]], success=True), brain(V.terminal)]
    assert oscillations(trace) == 2
    assert oscillations([brain(G[0]), brain(V.terminal)]) == 1  # a completion claimed while the twin says otherwise


def test_idle_plans_name_a_goal_already_met_or_a_cup_that_stands() -> None:
    trace = [twin([]), brain(G[0]), brain(G[3]),  # righting a cup while none lies fallen: 1
             twin([G[0]]), brain(G[0]), brain(G[0]),  # the large bowl again after it was placed: 2 more
             twin([G[0]], ["cup_a"]), brain(G[3]), twin([G[0]]), brain(G[1]),  # the fall, righted, then on: none
             twin([G[0], G[1], G[2]], success=True), brain(V.terminal)]
    assert idle_plans(trace) == 3
    assert idle_plans([brain(G[0]), brain(V.terminal)]) == 0  # an early terminal answer is the claim's measure


def test_anomaly_onset_to_flush_counts_ticks_from_the_push_frame() -> None:
    trace = [twin([], sim_time=1.95, tick=39), twin([], push_time=2.01, sim_time=2.05, tick=41),
             {"type": "trigger", "trigger": "completed", "sim_time": 2.1, "tick": 42},
             {"type": "trigger", "trigger": "anomaly", "sim_time": 2.2, "tick": 44}]
    assert flush_after_push(trace, 20.0) == 3
    wall = [{k: v for k, v in r.items() if k != "tick"} for r in trace]
    assert flush_after_push(wall, 20.0) == 3  # the wall clock's traces count the twin's time
    assert flush_after_push(trace[:3], 20.0) is None and flush_after_push(trace[:1], 20.0) is None


def test_how_an_episode_ended() -> None:
    assert ended_by({"outcome": "succeeded"}) == "claimed"
    assert ended_by({"outcome": "stopped", "reason": "the evaluator: the twin has shown ..."}) == "evaluator"
    assert ended_by({"outcome": "stopped", "reason": "stopped by the operator"}) == "stopped"
    assert ended_by({"outcome": "timeout"}) == "time limit"


def test_lockstep_trace_ignores_wall_times_and_counts_epochs_from_the_episode() -> None:
    def run(first: int, t: float) -> list[dict]:
        return [{"type": "clock", "tick": 0, "first_epoch": first, "t": t},
                {"type": "flush", "tick": 0, "epoch": first + 1, "why": "episode start", "t": t},
                {"type": "chunk", "tick": 0, "epoch": first + 1, "subtask": G[0], "executed": True, "actions": 50,
                 "seq": first * 7, "latency": t, "t": t},
                twin([], sim_time=0.05000000001, tick=1, t=t)]

    assert lockstep_trace(run(0, 0.1)) == lockstep_trace(run(5, 3.0))
    assert lockstep_trace(run(0, 0.1)) != lockstep_trace(run(0, 0.1)[:-1])
    with pytest.raises(ValueError, match="clock record"):
        lockstep_trace(run(0, 0.1)[1:])
