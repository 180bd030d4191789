"""The Critic's evaluation figures, computed from per-frame predictions on recorded episodes. Pure, no model.

- VOC (value-order correlation, GVL's metric): Spearman correlation of the predicted value with time inside each
  completed true segment (frames where the Critic gave a progress verdict; at least ``min_frames``), averaged
  over segments. A segment whose predictions are constant scores 0 (no ordering information).
- value MAE: mean |V_pred - V_true| over frames whose target is a bin and whose verdict is progress.
- The runtime preempts on an ``<aci>`` that its gate confirms (``trisystem.aci_gate``: ``confirm`` of the last
  ``window`` verdicts were ``<aci>``; the scheduler's defaults) and then holds while the ``<aci>`` run goes on; the
  metrics run the same gate over the per-frame verdicts (``preemptions``).
- ``<aci>`` recall: an accident (the onset of an anomalous segment, ``labels``) is caught when the runtime would be
  preempting on it: the Critic, asked about that segment's subtask, has a confirmed (or held) ``<aci>`` on a frame
  in [onset, onset + recall_window]. Frames past the segment's end are asked about the same subtask too, as the
  runtime keeps asking until the Critic fires (``EpisodePredictions.onset_p``).
- false alarms: an ``<aci>`` *event* is a preemption (the frame the gate confirms an ``<aci>``, not held); it is false
  when it lies outside every accident zone. The zone of an accident whose moment the recording
  pins (a drop, the push) is [onset, segment end + recall_window); an accident without a recorded moment (a missed
  grasp: the attempt is aimed off from its start) makes the whole failing attempt its zone, [segment start, end +
  recall_window). Reported per episode; ``aci_before_window`` counts the events inside such attempts but before
  their labelled ``<aci>`` window (early calls the strict window would have counted false).
- completion-trigger timing: for each completed segment (non-anomalous, and not the unfinished end of a failed
  episode), the first frame with V_pred > tau_succ(g) minus the segment's last frame; negative = early. Segments
  with no trigger are misses.
- questions about a subtask that does not run on the frame (the runtime asks them right after the Brain moves on,
  and when it repeats a subtask after an early completion; targets from ``labels.other_subtask_values``): value
  MAE, the rate of false completions (V_pred > tau_succ(g) where the true V is not) and the rate of ``<aci>``.
"""

from __future__ import annotations

import dataclasses
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from services.critic.learned.data import EpisodeLabels, completed_segments
from trisystem.aci_gate import AciGate, GateConfig
from trisystem.intervals import bootstrap_mean, wilson
from trisystem.progress import TAU_SUCC


def spearman(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); 0 when either side is constant."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two equal-length sequences of >= 2, got {len(x)} and {len(y)}")
    rx, ry = _rank(x), _rank(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return 0.0
    return float(((rx - rx.mean()) * (ry - ry.mean())).mean() / (sx * sy))


def _rank(a: np.ndarray) -> np.ndarray:
    order = np.argsort(a, kind="mergesort")
    ranks = np.empty(len(a))
    ranks[order] = np.arange(len(a), dtype=float)
    for v in np.unique(a):
        m = a == v
        if m.sum() > 1:
            ranks[m] = ranks[m].mean()
    return ranks


@dataclass(frozen=True)
class OtherAnswers:
    """The Critic's verdicts when asked about subtasks that do not run on the frame (``EpisodeLabels.other``)."""

    frame: np.ndarray  # (K,) int
    subtask: tuple[str, ...]
    kind: np.ndarray  # (K,) object: "progress" | "anomaly" | "no_verdict"
    value: np.ndarray  # (K,) float: the predicted V where kind == "progress", else NaN


@dataclass(frozen=True)
class EpisodePredictions:
    """The Critic's verdict on every frame of one episode (asked about the true subtask of that frame)."""

    labels: EpisodeLabels
    kind: np.ndarray  # (T,) object: "progress" | "anomaly" | "no_verdict" | "" (frame not evaluated)
    value: np.ndarray  # (T,) float: the predicted V where kind == "progress", else NaN
    p_aci: np.ndarray | None = None  # (T,) share of <aci> among the verdict tokens (for re-thresholding)
    bin_value: np.ndarray | None = None  # (T,) V of the most likely bin, whatever the kind
    # onset -> p_aci of its segment's subtask on frames [segment start, onset + recall_window], also past the
    # segment's end (asked as the runtime would): what recall is measured on
    onset_p: dict[int, np.ndarray] | None = None
    aci_threshold: float = 0.5  # the p_aci from which the verdicts in ``kind`` are <aci>
    other: OtherAnswers | None = None  # questions about subtasks that do not run on the frame

    def rethreshold(self, threshold: float) -> EpisodePredictions:
        """The verdicts this episode would get with ``aci_threshold = threshold`` (needs the diagnostics)."""
        if self.p_aci is None or self.bin_value is None:
            raise ValueError("rethreshold needs p_aci and bin_value")
        decided = (self.kind == "progress") | (self.kind == "anomaly")
        aci = decided & (self.p_aci >= threshold)
        kind = self.kind.copy()
        kind[decided] = "progress"
        kind[aci] = "anomaly"
        value = np.where(decided & ~aci, self.bin_value, np.nan)
        return dataclasses.replace(self, kind=kind, value=value, aci_threshold=threshold)

    def __post_init__(self) -> None:
        n = self.labels.length
        if len(self.kind) != n or len(self.value) != n:
            raise ValueError(f"episode {self.labels.index}: {len(self.kind)} verdicts for {n} frames")


def other_subtask_figures(true: np.ndarray, kind: np.ndarray, value: np.ndarray, tau: np.ndarray) -> dict:
    """The figures of questions about a subtask that does not run on the frame: ``true`` V, the verdict ``kind``,
    the predicted ``value`` (NaN unless progress) and tau_succ of the asked subtask, one entry per question."""
    kind = np.asarray(kind, dtype=object)
    prog = kind == "progress"
    below = prog & (true <= tau)
    false_done = int((value[below] > tau[below]).sum())
    aci = int((kind == "anomaly").sum())
    return {
        "questions": len(kind),
        "value_mae": float(np.abs(value[prog] - true[prog]).mean()) if prog.any() else float("nan"),
        "false_completion_rate": false_done / int(below.sum()) if below.any() else float("nan"),
        "false_completion_rate_ci95": wilson(false_done, int(below.sum())),
        "aci_rate": aci / len(kind) if len(kind) else float("nan"),
        "aci_rate_ci95": wilson(aci, len(kind)),
    }


RUNTIME_GATE = GateConfig()  # the scheduler's defaults
LETTER_GATE = GateConfig(confirm=1, window=1, rearm=1)  # Algorithm 1: every <aci> run preempts on its first frame


@dataclass(frozen=True)
class MetricConfig:
    recall_window: int = 10
    min_frames: int = 5
    gate: GateConfig = RUNTIME_GATE  # the runtime's <aci> confirmation


def preemptions(aci: np.ndarray, gate: GateConfig = RUNTIME_GATE) -> np.ndarray:
    """Per frame of a verdict stream (``aci``: the verdict was ``<aci>``): 1 where the runtime preempts on an
    ``<aci>``, 2 where it holds that preemption (the ``<aci>`` run goes on: it ends after the gate's ``rearm`` ticks
    without ``<aci>``; the scheduler's ``rearm_ticks`` limit on holding is not modelled), else 0."""
    state = np.zeros(len(aci), dtype=int)
    g = AciGate(gate)
    held = False
    for f, a in enumerate(np.asarray(aci, dtype=bool)):
        confirmed = g.tick(bool(a))
        if g.quiet:
            held = False
        if not a:
            continue
        if held:
            state[f] = 2
        elif confirmed:
            state[f] = 1
            held = True
            g.clear()
    return state


def aci_events(kind: np.ndarray, gate: GateConfig = LETTER_GATE) -> list[int]:
    """The frames on which the runtime preempts on ``<aci>`` (by default, the paper's: where each run starts)."""
    return [int(i) for i in np.flatnonzero(preemptions(kind == "anomaly", gate) == 1)]


def compute(preds: Sequence[EpisodePredictions], tau: Mapping[str, float] | None = None,
            config: MetricConfig = MetricConfig()) -> dict:
    """Every figure of the module doc over ``preds``."""
    tau = dict(tau or {})
    vocs: list[float] = []
    abs_err: list[float] = []
    before_window = 0
    timing: list[int] = []
    n_eval = n_nv = 0
    voc_by_subtask: dict[str, list[float]] = {}
    tally: defaultdict[str, Counter[str]] = defaultdict(Counter)  # per subtask: accidents, completions
    episode_false_alarms: list[int] = []
    other_true: list[float] = []
    other_tau: list[float] = []
    other_kind: list[str] = []
    other_value: list[float] = []
    for p in preds:
        el = p.labels
        if p.other is not None:
            other_true.extend(float(el.other[g][f]) for f, g in zip(p.other.frame, p.other.subtask, strict=True))
            other_tau.extend(tau.get(g, TAU_SUCC) for g in p.other.subtask)
            other_kind.extend(p.other.kind)
            other_value.extend(p.other.value)
        evaluated = p.kind != ""
        n_eval += int(evaluated.sum())
        n_nv += int((p.kind == "no_verdict").sum())
        prog = p.kind == "progress"
        target_bin = (el.text != "") & ~el.aci
        m = prog & target_bin
        abs_err.extend(np.abs(p.value[m] - el.value[m]).tolist())
        done = completed_segments(el)
        for seg in done:
            idx = np.arange(seg.start, seg.end)
            idx = idx[prog[idx]]
            if len(idx) >= config.min_frames:
                r = spearman(idx, p.value[idx])
                vocs.append(r)
                voc_by_subtask.setdefault(seg.subtask, []).append(r)
        zone = np.zeros(el.length, dtype=bool)
        early = np.zeros(el.length, dtype=bool)
        for seg in el.segments:
            if seg.onset is None:
                continue
            tally[seg.subtask]["aci_onsets"] += 1
            if p.onset_p is not None and seg.onset in p.onset_p:
                asked = p.onset_p[seg.onset] >= p.aci_threshold
            else:
                asked = p.kind[seg.start:seg.end] == "anomaly"
            first = seg.onset - seg.start
            window = preemptions(asked, config.gate)[first:first + config.recall_window + 1]
            tally[seg.subtask]["aci_caught"] += int(window.any())
            if seg.onset_recorded:
                zone[seg.onset:seg.end + config.recall_window] = True
            else:  # no recorded moment: the whole failing attempt
                zone[seg.start:seg.end + config.recall_window] = True
                early[seg.start:seg.onset] = True
        events = aci_events(p.kind, config.gate)
        episode_false_alarms.append(sum(1 for f in events if not zone[f]))
        before_window += sum(1 for f in events if early[f])
        for seg in done:
            t = tau.get(seg.subtask, TAU_SUCC)
            idx = np.arange(seg.start, seg.end)
            trig = idx[prog[idx] & (p.value[idx] > t)]
            tally[seg.subtask]["completions"] += 1
            if len(trig):
                timing.append(int(trig[0]) - (seg.end - 1))
                tally[seg.subtask]["completion_triggered"] += 1
                tally[seg.subtask]["completion_early_by_more_than_10"] += int(timing[-1] < -10)
    total = sum(tally.values(), Counter())
    onsets, caught, completed = total["aci_onsets"], total["aci_caught"], total["completions"]
    false_alarms = sum(episode_false_alarms)
    n_ep = max(1, len(preds))
    t_arr = np.array(timing, dtype=float)
    return {
        "episodes": len(preds),
        "frames_evaluated": n_eval,
        "no_verdict": n_nv,
        "no_verdict_rate": n_nv / max(1, n_eval),
        "voc": float(np.mean(vocs)) if vocs else float("nan"),
        "voc_segments": len(vocs),
        "voc_ci95": bootstrap_mean(vocs),
        "per_subtask": _per_subtask(voc_by_subtask, tally),
        "value_mae": float(np.mean(abs_err)) if abs_err else float("nan"),
        "aci_onsets": onsets,
        "aci_recall": caught / onsets if onsets else float("nan"),
        "aci_recall_ci95": wilson(caught, onsets),
        "false_alarms": false_alarms,
        "false_alarms_per_episode": false_alarms / n_ep,
        "false_alarms_per_episode_ci95": bootstrap_mean(episode_false_alarms),
        "aci_before_window": before_window,
        "completion": {
            "segments": completed,
            "triggered": len(timing),
            "missed": completed - len(timing),
            "mean_abs_error_frames": float(np.abs(t_arr).mean()) if len(t_arr) else float("nan"),
            "median_error_frames": float(np.median(t_arr)) if len(t_arr) else float("nan"),
            "early_by_more_than_10": int((t_arr < -10).sum()),
        },
        "other_subtask": other_subtask_figures(np.array(other_true), np.array(other_kind, dtype=object),
                                               np.array(other_value, dtype=float), np.array(other_tau)),
    }


def _per_subtask(vocs: Mapping[str, list[float]], tally: Mapping[str, Counter[str]]) -> dict:
    """Per subtask: VOC with its interval over segments, accidents caught and completions triggered, with
    Wilson intervals."""
    out = {}
    for g in sorted(set(vocs) | set(tally)):
        c = tally.get(g, Counter())
        onsets, caught, done, triggered = (c[k] for k in ("aci_onsets", "aci_caught", "completions",
                                                             "completion_triggered"))
        out[g] = {
            "voc": float(np.mean(vocs[g])) if vocs.get(g) else float("nan"),
            "voc_ci95": bootstrap_mean(vocs.get(g, [])),
            "voc_segments": len(vocs.get(g, [])),
            "aci_onsets": onsets,
            "aci_recall": caught / onsets if onsets else float("nan"),
            "aci_recall_ci95": wilson(caught, onsets),
            "completions": done,
            "completion_triggered_rate": triggered / done if done else float("nan"),
            "completion_triggered_ci95": wilson(triggered, done),
            "completion_early_by_more_than_10": c["completion_early_by_more_than_10"],
        }
    return out
