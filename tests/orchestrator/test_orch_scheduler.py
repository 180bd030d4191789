"""Algorithm 1, line by line (paper §3.4): triggers, their priority, the V_max / t_stag bookkeeping, modes."""

from __future__ import annotations

import math

import pytest

from orchestrator.scheduler import CONTINUE, HELD, SETTLING, UNCONFIRMED, BrainQuery, Mode, Scheduler, SchedulerConfig
from trisystem import vocabulary
from trisystem.progress import N_STAG, TAU_SUCC, value_to_bin
from trisystem.verdict import Verdict

VOCAB = vocabulary.load()
G0 = VOCAB.subtasks[0].text
G1 = VOCAB.subtasks[1].text


def progress(v: float) -> Verdict:
    return Verdict(kind="progress", text=str(value_to_bin(v)), value=v, bin=value_to_bin(v))


ANOMALY = Verdict(kind="anomaly", text="<aci>")
NO_VERDICT = Verdict(kind="no_verdict", text="banana")


def tri(config: SchedulerConfig | None = None) -> Scheduler:
    """A tri-mode scheduler that has started on G0; by default without the settle extension (tested on its own)."""
    s = Scheduler(VOCAB, Mode.TRI, config or SchedulerConfig(settle_ticks=0))
    assert s.start() == BrainQuery(reason="start", memory="")
    s.on_brain_answer(G0)
    return s


def test_defaults_are_the_papers() -> None:
    c = SchedulerConfig()
    assert c.tau_succ == TAU_SUCC == -0.041
    assert c.n_stag == N_STAG == 180


# Algorithm 1 to the letter: a trigger fires on every tick its condition holds, <aci> on its first tick.
LETTER = SchedulerConfig(settle_ticks=0, rearm_ticks=0, aci_confirm=1)


def test_without_rearm_a_persisting_condition_fires_on_every_tick() -> None:
    s = tri(LETTER)
    for _ in range(5):
        assert s.on_verdict(progress(-0.01)).trigger == "completed"
        s.on_brain_answer(G0)  # the Brain disagrees: same subtask again
    assert s.triggers == {"completed": 5} and s.held_ticks == 0


def test_rearm_holds_a_rejected_completion_until_v_drops_or_rearm_ticks_pass() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, rearm_ticks=3))
    assert s.on_verdict(progress(-0.01)).trigger == "completed"
    s.on_brain_answer(G0)  # rejected: the Brain names the same subtask
    assert [s.on_verdict(progress(-0.01)) for _ in range(3)] == [HELD] * 3
    assert s.held_ticks == 3
    assert s.on_verdict(progress(-0.01)).trigger == "completed"  # held long enough: fires again
    s.on_brain_answer(G0)
    assert s.on_verdict(progress(-0.3)) is CONTINUE  # the condition cleared: armed again
    assert s.on_verdict(progress(-0.01)).trigger == "completed"


def test_rearm_a_new_subtask_is_a_new_question() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, rearm_ticks=3))
    assert s.on_verdict(progress(-0.01)).trigger == "completed"
    s.on_brain_answer(G1)
    assert s.on_verdict(progress(-0.01)).trigger == "completed"


def test_rearm_holds_one_aci_run_and_counts_it_as_stagnation() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, rearm_ticks=20, n_stag=4, aci_confirm=1))
    assert s.on_verdict(ANOMALY).trigger == "anomaly"
    s.on_brain_answer(G0)
    assert [s.on_verdict(ANOMALY) for _ in range(3)] == [HELD] * 3
    assert s.t_stag == 3
    assert s.on_verdict(ANOMALY).trigger == "stagnation"  # no progress seen for N_stag ticks
    s.on_brain_answer(G0)
    assert s.on_verdict(ANOMALY).trigger == "anomaly"  # stagnation is never held: the next <aci> fires
    s.on_brain_answer(G0)
    assert [s.on_verdict(progress(-0.5 + i / 100)) for i in range(5)] == [CONTINUE] * 5  # aci_rearm: run over
    assert s.on_verdict(ANOMALY).trigger == "anomaly"


def test_rearm_holds_a_flickering_aci_run_until_aci_rearm_ticks_pass_without_aci() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, rearm_ticks=20, aci_confirm=2, aci_window=5, aci_rearm=3))
    assert [s.on_verdict(v).trigger for v in (ANOMALY, ANOMALY)] == [None, "anomaly"]
    s.on_brain_answer(G0)
    flicker = [progress(-0.5), ANOMALY, ANOMALY, progress(-0.5), progress(-0.5), ANOMALY]
    assert [s.on_verdict(v) for v in flicker] == [CONTINUE, UNCONFIRMED, HELD, CONTINUE, CONTINUE, HELD]
    assert [s.on_verdict(progress(-0.5)) for _ in range(3)] == [CONTINUE] * 3  # three without <aci>: re-armed
    assert s.on_verdict(ANOMALY).trigger == "anomaly"  # confirmed by the <aci> 4 ticks back
    assert s.triggers == {"anomaly": 2} and s.held_ticks == 2


def test_aci_rearm_1_rearms_on_the_first_tick_without_aci() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, rearm_ticks=20, aci_confirm=2, aci_window=5, aci_rearm=1))
    assert [s.on_verdict(v).trigger for v in (ANOMALY, ANOMALY)] == [None, "anomaly"]
    s.on_brain_answer(G0)
    assert [s.on_verdict(v).trigger for v in (progress(-0.5), ANOMALY, ANOMALY)] == [None, None, "anomaly"]


def test_rearm_ticks_must_be_whole_and_not_negative() -> None:
    with pytest.raises(ValueError, match="rearm_ticks"):
        SchedulerConfig(rearm_ticks=-1)
    with pytest.raises(ValueError, match="aci_rearm"):
        SchedulerConfig(aci_rearm=0)


def test_settle_withholds_a_completion_on_the_first_ticks_after_each_brain_answer() -> None:
    s = tri(SchedulerConfig(settle_ticks=3))
    assert [s.on_verdict(progress(-0.01)) for _ in range(3)] == [SETTLING] * 3  # the previous subtask's end in view
    assert s.on_verdict(progress(-0.01)).trigger == "completed"  # the fourth tick after the answer
    s.on_brain_answer(G1)
    assert s.on_verdict(progress(-0.5)) is CONTINUE
    assert [s.on_verdict(progress(-0.01)) for _ in range(2)] == [SETTLING] * 2  # counted from G1's answer
    assert s.on_verdict(progress(-0.01)).trigger == "completed"
    assert s.t_stag == 0 and s.triggers == {"completed": 2}


def test_settle_leaves_aci_and_stagnation_alone() -> None:
    s = tri(SchedulerConfig(settle_ticks=10, aci_confirm=1, n_stag=2))
    assert s.on_verdict(ANOMALY).trigger == "anomaly"  # an accident right after an answer still fires
    s.on_brain_answer(G0)
    assert s.on_verdict(progress(-0.5)) is CONTINUE
    assert s.on_verdict(progress(-0.6)) is CONTINUE
    assert s.on_verdict(progress(-0.6)).trigger == "stagnation"


def test_settle_ticks_must_be_whole_and_not_negative() -> None:
    with pytest.raises(ValueError, match="settle_ticks"):
        SchedulerConfig(settle_ticks=-1)


def test_aci_fires_once_confirmed_within_the_window() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, aci_confirm=2, aci_window=3, n_stag=20))
    assert s.on_verdict(ANOMALY) is UNCONFIRMED  # one <aci> tick: not yet
    assert s.t_stag == 1  # counted as a tick without progress
    assert [s.on_verdict(progress(-0.5)) for _ in range(2)] == [CONTINUE] * 2
    assert s.on_verdict(ANOMALY) is UNCONFIRMED  # the first one left the window of 3 ticks
    assert s.on_verdict(NO_VERDICT) is CONTINUE  # not a tick: the window does not move
    assert s.on_verdict(progress(-0.5)) is CONTINUE
    assert s.on_verdict(ANOMALY).trigger == "anomaly"  # two of the last three
    s.on_brain_answer(G1)
    assert s.on_verdict(ANOMALY) is UNCONFIRMED  # the window starts afresh after a trigger
    assert s.on_verdict(ANOMALY).trigger == "anomaly"
    assert s.triggers == {"anomaly": 2} and s.unconfirmed_ticks == 3
    with pytest.raises(ValueError, match="aci_confirm"):
        SchedulerConfig(aci_confirm=0)
    with pytest.raises(ValueError, match="exceed"):
        SchedulerConfig(aci_confirm=3, aci_window=2)


def test_line1_init() -> None:
    s = Scheduler(VOCAB)
    assert s.v_max == -math.inf and s.t_stag == 0 and s.subtask is None
    assert s.start() == BrainQuery("start", "")
    s.on_brain_answer(G0)
    assert s.subtask == G0


def test_line5_6_tracking() -> None:
    s = tri()
    assert s.on_verdict(progress(-0.9)) is CONTINUE
    assert (s.v_max, s.t_stag) == (-0.9, 0)  # any V beats -inf: t_stag <- 0
    s.on_verdict(progress(-0.95))
    assert (s.v_max, s.t_stag) == (-0.9, 1)  # no new maximum: t_stag + 1, V_max kept
    s.on_verdict(progress(-0.9))
    assert (s.v_max, s.t_stag) == (-0.9, 2)  # equal is not greater (strict >)
    s.on_verdict(progress(-0.5))
    assert (s.v_max, s.t_stag) == (-0.5, 0)


def test_anomaly_trigger_memory_and_resets() -> None:
    s = tri(LETTER)
    s.on_verdict(progress(-0.5))
    s.on_verdict(progress(-0.6))
    d = s.on_verdict(ANOMALY)
    assert d.trigger == "anomaly" and d.memory == VOCAB.memory_accident == "accident happened"
    assert not d.reset_robot
    assert d.brain_query == BrainQuery("anomaly", "accident happened")
    assert s.v_max == -math.inf and s.t_stag == 0  # l.17


def test_completion_trigger_is_strictly_above_tau() -> None:
    s = tri()
    assert s.on_verdict(progress(TAU_SUCC)) is CONTINUE  # V_t > tau, not >=
    d = s.on_verdict(progress(-0.03))
    assert d.trigger == "completed" and d.memory == f"{G0} completed" == VOCAB.completed(G0)
    assert not d.reset_robot
    assert s.v_max == -math.inf and s.t_stag == 0


def test_stagnation_trigger_resets_robot_at_n_stag() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=5))
    s.on_verdict(progress(-0.5))
    for _ in range(4):
        assert s.on_verdict(progress(-0.6)) is CONTINUE
    assert s.t_stag == 4
    d = s.on_verdict(progress(-0.6))  # t_stag reaches N_stag
    assert d.trigger == "stagnation" and d.memory == VOCAB.memory_stagnation == "stagnation timeout"
    assert d.reset_robot
    assert s.v_max == -math.inf and s.t_stag == 0


def test_paper_n_stag_counts_180_ticks() -> None:
    s = tri()
    s.on_verdict(progress(-0.5))
    decisions = [s.on_verdict(progress(-0.5)) for _ in range(N_STAG)]
    assert all(d is CONTINUE for d in decisions[:-1])
    assert decisions[-1].trigger == "stagnation"


def test_reset_only_on_stagnation() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=2, aci_confirm=1))
    for verdict in (ANOMALY, progress(-0.01)):
        s.on_brain_answer(G0)
        d = s.on_verdict(verdict)
        assert d.trigger is not None and not d.reset_robot


def test_priority_anomaly_over_completion_and_stagnation() -> None:
    # <aci> carries no V_t, so it can coincide only with a stagnation count already at the limit - 1.
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=2, aci_confirm=1))
    s.on_verdict(progress(-0.5))
    s.on_verdict(progress(-0.5))  # t_stag = 1: the next non-improving tick would stagnate
    assert s.on_verdict(ANOMALY).trigger == "anomaly"


def test_priority_completion_over_stagnation() -> None:
    # A tick above tau that is not a new maximum also satisfies t_stag >= N_stag: completion wins (l.10 before l.12).
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=1, tau_succ=-0.05))
    s.v_max = -0.01  # a maximum above the coming value, so this tick does not improve on it
    d = s.on_verdict(progress(-0.02))
    assert s.triggers == {"completed": 1}
    assert d.trigger == "completed" and not d.reset_robot


def test_no_trigger_holds_state() -> None:
    s = tri()
    for v in (-1.0, -0.8, -0.6, -0.4, -0.2, -0.1, -0.05):
        assert s.on_verdict(progress(v)) is CONTINUE
    assert s.v_max == -0.05 and s.subtask == G0


def test_no_verdict_is_counted_not_acted_on() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=1))
    s.on_verdict(progress(-0.5))
    for _ in range(10):
        assert s.on_verdict(NO_VERDICT) is CONTINUE
    assert s.no_verdicts == 10 and s.t_stag == 0 and s.v_max == -0.5 and s.ticks == 1


def test_per_subtask_thresholds() -> None:
    config = SchedulerConfig(settle_ticks=0, tau_succ_by_subtask={G0: -0.2}, n_stag_by_subtask={G1: 2})
    s = tri(config)
    assert s.on_verdict(progress(-0.15)).trigger == "completed"  # G0's own tau
    s.on_brain_answer(G1)
    assert s.on_verdict(progress(-0.15)) is CONTINUE  # G1 uses the default tau
    s.on_verdict(progress(-0.15))
    assert s.on_verdict(progress(-0.15)).trigger == "stagnation"  # G1's own N_stag = 2


def test_memory_strings_come_from_the_vocabulary() -> None:
    s = tri()
    for sub in VOCAB.subtasks + VOCAB.arm_explicit:
        s.on_brain_answer(sub.text)
        assert s.on_verdict(progress(0.0)).memory == VOCAB.completed(sub.text)


def test_brain_answer_must_be_in_vocabulary() -> None:
    s = tri()
    with pytest.raises(ValueError, match="not in the arrange_tableware vocabulary"):
        s.on_brain_answer("make coffee")
    s.on_brain_answer(VOCAB.terminal)
    assert s.terminal


def test_bad_config_and_verdicts() -> None:
    with pytest.raises(ValueError, match="tau_succ"):
        SchedulerConfig(tau_succ=0.5)
    with pytest.raises(ValueError, match="n_stag"):
        SchedulerConfig(n_stag=0)
    s = tri()
    with pytest.raises(ValueError, match="not a progress value"):
        s.on_verdict(Verdict(kind="progress", text="?", value=None))
    with pytest.raises(ValueError, match="no active subtask"):
        Scheduler(VOCAB).on_verdict(progress(-0.5))


def test_dual_mode_brain_per_chunk_no_memory_no_critic() -> None:
    s = Scheduler(VOCAB, Mode.DUAL)
    assert s.start() is None
    assert not s.uses_critic
    for _ in range(3):
        assert s.chunk_query() == BrainQuery(reason="chunk", memory="")
        s.on_brain_answer(G0)
    with pytest.raises(ValueError, match="runs no Critic"):
        s.on_verdict(progress(-0.5))


def test_single_mode_instruction_straight_to_cerebellum() -> None:
    s = Scheduler(VOCAB, Mode.SINGLE)
    assert s.start() is None and s.chunk_query() is None
    assert s.subtask == VOCAB.instruction
    assert not s.uses_critic
    with pytest.raises(ValueError, match="no Brain"):
        s.on_brain_answer(G0)


def test_tri_mode_needs_no_brain_per_chunk() -> None:
    assert tri().chunk_query() is None


def test_trigger_counts() -> None:
    s = tri(SchedulerConfig(settle_ticks=0, n_stag=1, aci_confirm=1))
    s.on_verdict(ANOMALY)
    s.on_brain_answer(G0)
    s.on_verdict(progress(-0.01))
    s.on_brain_answer(G1)
    s.on_verdict(progress(-0.5))
    s.on_verdict(progress(-0.5))
    assert s.triggers == {"anomaly": 1, "completed": 1, "stagnation": 1}
