"""Algorithm 1 of the paper, "Critic-Guided Dynamic Scheduling", as one pure module (no I/O, threads or clocks).

Read it beside the paper's Algorithm 1 (and §3.4, "Dynamic Preemption Logic"); comments ``l.N`` name its lines:

    l.1   Init A <- {}, t_stag <- 0, V_max <- -inf, g_t <- Brain(O_0, l)            -> ``start()`` / ``on_brain_answer``
    l.4   V_t, y_t <- C(O_t, g_t)                       (System 3, async)            -> the caller's critic loop
    l.5   t_stag <- (V_t > V_max) ? 0 : t_stag + 1                                   -> ``on_verdict``
    l.6   V_max <- max(V_max, V_t)
    l.7   m <- None
    l.8   if y_t == <aci>:        m <- "accident happened"
    l.10  elif V_t > tau_succ:    m <- g_t + " completed"
    l.12  elif t_stag >= N_stag:  Reset Robot State; m <- "stagnation timeout"
    l.16  if m != None: A <- {}, V_max <- -inf, t_stag <- 0                          -> the returned ``Decision``
    l.18                g_t <- Brain(O_t, l, m)         (System 2 sync)              -> caller, then ``on_brain_answer``
    l.20  if A is empty: A <- Cerebellum(O_t, s_t, g_t) (System 1 sync)              -> ``chunk_query()`` / ``subtask``

The scheduler decides; the caller (``orchestrator.session``) does what a ``Decision`` says: flush the buffer A (an epoch
bump), reset the robot, query the Brain with m. One ``on_verdict`` call is one critic tick, so N_stag counts ticks.

Three extensions, each turned off by one setting (``rearm_ticks`` 0, ``aci_confirm`` 1 and ``settle_ticks`` 0 is
Algorithm 1 to the letter):

- ``SchedulerConfig.rearm_ticks`` (20 by default): once ``<aci>`` or "g completed" has fired, the same condition on
  the following ticks (the ``<aci>`` run goes on; V_t stays above tau_succ after the Brain answered g again) is
  held for up to ``rearm_ticks`` ticks instead of firing on every one. A tick on which V_t is not above tau_succ
  re-arms a completion; ``aci_rearm`` (5 by default; 1 re-arms on the first) ticks in a row without ``<aci>`` re-arm
  an accident; a Brain answer naming another subtask re-arms both. Why: a learned Critic keeps a wrong verdict for a
  while, and to the letter that is one preemption (a flush and a Brain call) per tick; its ``<aci>`` runs flicker
  (``<aci>``, a progress tick, ``<aci>``), and when one progress tick re-armed the trigger it fired every 3 ticks.
  Held ``<aci>`` ticks count toward t_stag (no progress seen).
- ``SchedulerConfig.aci_confirm`` of ``aci_window`` (``trisystem.aci_gate``, 2 of 5 by default): l.8 fires on an
  ``<aci>`` once that many of the last ``aci_window`` critic ticks since the last trigger said ``<aci>``; an
  unconfirmed ``<aci>`` tick counts toward t_stag like a held one. Why: many of a learned Critic's false ``<aci>``
  are single ticks, while a real accident keeps coming back.
- ``SchedulerConfig.settle_ticks`` (20 by default): l.10 fires only from the critic tick after the first
  ``settle_ticks`` ticks that judged the subtask the Brain last named; a completion seen earlier is withheld
  (``settling``). Why: right after a switch the frame still shows the previous subtask's end, and a Critic that
  reads the scene more than its prompt calls the new subtask done on those first frames.

What each extension measured is in ``services/critic/learned/README.md``.

Modes (the paper's Table 1 rows, one runtime):

- ``tri``: the paper's system, as above.
- ``dual``: the Brain is re-queried for every action chunk from the instruction alone: no Critic, no memory m.
- ``single``: no Brain and no Critic; the global instruction l goes straight to the Cerebellum as its subtask.

The memory strings come from the task vocabulary (``trisystem.vocabulary``); nothing here hard-codes them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

from trisystem.aci_gate import ACI_CONFIRM, ACI_REARM, ACI_WINDOW, AciGate, GateConfig
from trisystem.progress import N_STAG, TAU_SUCC
from trisystem.verdict import Verdict
from trisystem.vocabulary import Vocabulary

Trigger = Literal["anomaly", "completed", "stagnation"]
BrainReason = Literal["start", "completed", "anomaly", "stagnation", "chunk"]
Withheld = Literal["held", "unconfirmed", "settling"]


class Mode(StrEnum):
    """Which of the paper's systems runs: the Tri-System, or one of its two baselines."""

    TRI = "tri"
    DUAL = "dual"
    SINGLE = "single"


@dataclass(frozen=True)
class SchedulerConfig:
    """Thresholds of Algorithm 1. Per-subtask values (e.g. from a Critic calibration) override the defaults."""

    tau_succ: float = TAU_SUCC
    n_stag: int = N_STAG
    tau_succ_by_subtask: Mapping[str, float] = field(default_factory=dict)
    n_stag_by_subtask: Mapping[str, int] = field(default_factory=dict)
    rearm_ticks: int = 20  # a trigger that fired is held this many ticks while its condition persists (module doc)
    aci_confirm: int = ACI_CONFIRM  # <aci> ticks among the last aci_window before l.8 fires (module doc)
    aci_window: int = ACI_WINDOW
    aci_rearm: int = ACI_REARM  # ticks in a row without <aci> that re-arm a held accident trigger (module doc)
    settle_ticks: int = 20  # critic ticks after a Brain answer on which l.10 does not fire yet (module doc)

    def __post_init__(self) -> None:
        for name, tau in {"default": self.tau_succ, **self.tau_succ_by_subtask}.items():
            if not -1.0 <= tau <= 0.0:
                raise ValueError(f"tau_succ for {name}: {tau} is outside the Critic's value range [-1, 0]")
        for name, n in {"default": self.n_stag, **self.n_stag_by_subtask}.items():
            if int(n) != n or n < 1:
                raise ValueError(f"n_stag for {name}: {n} must be a whole number of critic ticks >= 1")
        if int(self.rearm_ticks) != self.rearm_ticks or self.rearm_ticks < 0:
            raise ValueError(f"rearm_ticks: {self.rearm_ticks} must be a whole number of critic ticks >= 0")
        if int(self.settle_ticks) != self.settle_ticks or self.settle_ticks < 0:
            raise ValueError(f"settle_ticks: {self.settle_ticks} must be a whole number of critic ticks >= 0")
        _ = self.gate  # raises for bad values

    @property
    def gate(self) -> GateConfig:
        """The ``<aci>`` confirmation."""
        return GateConfig(self.aci_confirm, self.aci_window, self.aci_rearm)

    def tau_for(self, subtask: str) -> float:
        """tau_succ of ``subtask``."""
        return self.tau_succ_by_subtask.get(subtask, self.tau_succ)

    def n_stag_for(self, subtask: str) -> int:
        """N_stag of ``subtask``."""
        return int(self.n_stag_by_subtask.get(subtask, self.n_stag))


@dataclass(frozen=True)
class BrainQuery:
    """Ask the Brain for g_t with memory m ("" is None), for the counted ``reason``."""

    reason: BrainReason
    memory: str


@dataclass(frozen=True)
class Decision:
    """What one critic tick asks for. ``trigger`` None: keep executing (``withheld`` says when a trigger's condition
    held but an extension kept it back: ``held`` by rearm_ticks, ``unconfirmed`` by the <aci> gate, ``settling`` by
    settle_ticks). Otherwise flush A, reset the robot if ``reset_robot``, and query the Brain with ``memory``."""

    trigger: Trigger | None = None
    memory: str | None = None
    reset_robot: bool = False
    withheld: Withheld | None = None

    @property
    def brain_query(self) -> BrainQuery | None:
        """The Brain call this decision asks for (l.18), if any."""
        if self.trigger is None or self.memory is None:
            return None
        return BrainQuery(reason=self.trigger, memory=self.memory)


CONTINUE = Decision()
HELD = Decision(withheld="held")
UNCONFIRMED = Decision(withheld="unconfirmed")
SETTLING = Decision(withheld="settling")


class Scheduler:
    """The state of Algorithm 1 for one episode: g_t, V_max, t_stag."""

    def __init__(self, vocab: Vocabulary, mode: Mode = Mode.TRI, config: SchedulerConfig | None = None,
                 instruction: str | None = None) -> None:
        self.vocab = vocab
        self.mode = Mode(mode)
        self.config = config or SchedulerConfig()
        self.instruction = vocab.instruction if instruction is None else instruction  # l
        if not self.instruction.strip():
            raise ValueError("the instruction is empty")
        self.subtask: str | None = None  # g_t; None until the Brain has answered
        self.v_max = -math.inf
        self.t_stag = 0
        self.ticks = 0
        self.no_verdicts = 0  # "no_verdict" answers are counted, never acted on
        self.triggers: dict[str, int] = {}
        self.held: Trigger | None = None  # the trigger that fired and whose condition has not cleared yet
        self.held_ticks = 0  # ticks on which a held trigger did not fire again (all episode)
        self._held_run = 0
        self._gate = AciGate(self.config.gate)
        self.unconfirmed_ticks = 0  # <aci> ticks that did not fire for want of confirmation (all episode)
        self._answered_at = 0  # ``ticks`` when the Brain last answered (settle_ticks counts from there)
        if self.mode is Mode.SINGLE:
            self.subtask = self.instruction  # single-system: l straight to the Cerebellum

    @property
    def uses_critic(self) -> bool:
        """Only the Tri-System runs the Critic."""
        return self.mode is Mode.TRI

    @property
    def terminal(self) -> bool:
        """The Brain answered the vocabulary's terminal subtask: the episode is over."""
        return self.subtask == self.vocab.terminal

    def start(self) -> BrainQuery | None:
        """l.1: init the tracking state; the first Brain query (tri), or None (dual plans per chunk, single never)."""
        self._reset_tracking()
        if self.mode is Mode.TRI:
            return BrainQuery(reason="start", memory="")
        return None

    def chunk_query(self) -> BrainQuery | None:
        """l.20, before A <- Cerebellum(...): dual re-queries the Brain for every chunk, without memory."""
        if self.mode is Mode.DUAL:
            return BrainQuery(reason="chunk", memory="")
        return None

    def on_brain_answer(self, subtask: str) -> None:
        """l.1 / l.18: g_t <- the Brain's answer; a string outside the vocabulary raises ``ValueError``."""
        if self.mode is Mode.SINGLE:
            raise ValueError("the single-system mode has no Brain")
        if subtask != self.vocab.terminal:
            try:
                self.vocab.get(subtask)
            except KeyError as e:
                raise ValueError(f"the Brain answered {subtask!r}, which is not in the {self.vocab.task} "
                                 "vocabulary") from e
        if subtask != self.subtask:
            self.held = None  # a new question: every trigger is armed
        self.subtask = subtask
        self._answered_at = self.ticks

    def on_verdict(self, verdict: Verdict) -> Decision:
        """One critic tick (l.5-l.17) for the verdict y_t / V_t on the active subtask g_t."""
        if not self.uses_critic:
            raise ValueError(f"the {self.mode} mode runs no Critic")
        if self.subtask is None:
            raise ValueError("no active subtask: the Brain has not answered yet")
        if verdict.kind == "no_verdict":
            self.no_verdicts += 1
            return CONTINUE
        self.ticks += 1
        g = self.subtask
        outcome = CONTINUE
        if verdict.kind == "anomaly":  # y_t == <aci>: no V_t this tick, so l.5-l.6 do not apply
            if not self._gate.tick(True):
                self.unconfirmed_ticks += 1
                outcome = UNCONFIRMED
            elif self._holds("anomaly"):
                outcome = HELD
            else:
                return self._preempt("anomaly", self.vocab.memory_accident)  # l.8-l.9
            self.t_stag += 1  # not confirmed yet, or the same <aci> run: no progress seen
        else:
            self._gate.tick(False)
            if verdict.kind != "progress" or verdict.value is None:
                raise ValueError(f"verdict kind {verdict.kind!r} with value {verdict.value!r} is not a progress "
                                 "value")
            v_t = float(verdict.value)
            self.t_stag = 0 if v_t > self.v_max else self.t_stag + 1  # l.5
            self.v_max = max(self.v_max, v_t)  # l.6
            done = v_t > self.config.tau_for(g)
            if (self.held == "anomaly" and self._gate.quiet) or (self.held == "completed" and not done):
                self.held = None  # the condition cleared: armed again
            if done:  # l.10
                if self.ticks - self._answered_at <= self.config.settle_ticks:
                    outcome = SETTLING
                elif not self._holds("completed"):
                    return self._preempt("completed", self.vocab.completed(g))  # l.11
                else:
                    outcome = HELD
        if self.t_stag >= self.config.n_stag_for(g):  # l.12
            return self._preempt("stagnation", self.vocab.memory_stagnation, reset_robot=True)  # l.13
        return outcome

    def _preempt(self, trigger: Trigger, memory: str, reset_robot: bool = False) -> Decision:
        """l.16-l.17: a trigger fired: A <- {}, V_max <- -inf, t_stag <- 0; the caller queries the Brain (l.18)."""
        self._reset_tracking()
        self.triggers[trigger] = self.triggers.get(trigger, 0) + 1
        self.held = trigger if self.config.rearm_ticks and trigger != "stagnation" else None
        self._held_run = 0
        return Decision(trigger=trigger, memory=memory, reset_robot=reset_robot)

    def _holds(self, trigger: Trigger) -> bool:
        """Whether this tick's ``trigger`` is held: it fired, its condition has held on every tick since, and fewer
        than ``rearm_ticks`` ticks have been held."""
        if self.held != trigger or self._held_run >= self.config.rearm_ticks:
            return False
        self._held_run += 1
        self.held_ticks += 1
        return True

    def _reset_tracking(self) -> None:
        self.v_max = -math.inf
        self.t_stag = 0
        self._gate.clear()
