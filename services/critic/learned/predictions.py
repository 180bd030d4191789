"""The Critic's verdicts on recorded episodes, the way the runtime asks: every labeled frame about its running
subtask, each accident's subtask past its segment's end, and questions about subtasks that are not running.
Evaluation and calibration both read these."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.common.learned.tiles import episode_tiles
from services.critic.learned import data as D
from services.critic.learned import model as M
from services.critic.learned.decoding import DEFAULT_DECODE, DecodeConfig, predict
from services.critic.learned.metrics import EpisodePredictions, OtherAnswers


def predict_episode(critic: M.CriticModel, ds: Any, el: D.EpisodeLabels, batch: int = 32,
                    decode: DecodeConfig = DEFAULT_DECODE, recall_window: int = 10,
                    other_stride: int = 5) -> EpisodePredictions:
    """The Critic's verdict on every labeled frame of one episode, plus each accident's ``<aci>`` shares up to
    ``recall_window`` frames past its onset (asking the accident's subtask past its segment's end, as the runtime
    would), plus, on every ``other_stride``-th frame, the questions about each subtask that does not run there but
    has a target (0 = none)."""
    kind = np.full(el.length, "", dtype=object)
    value = np.full(el.length, np.nan)
    p_aci = np.zeros(el.length)
    bin_value = np.full(el.length, np.nan)
    extra: dict[int, list[int]] = {}  # frame -> onsets whose subtask must be asked there (past a segment's end)
    asked: dict[int, dict[int, float]] = {}  # onset -> frame -> p_aci of those questions
    onset_subtask: dict[int, str] = {}
    for seg in el.segments:
        if seg.onset is not None:
            asked[seg.onset] = {}
            onset_subtask[seg.onset] = seg.subtask
            for f in range(seg.onset, min(el.length, seg.onset + recall_window + 1)):
                if f >= seg.end and el.subtask[f] != seg.subtask:
                    extra.setdefault(f, []).append(seg.onset)
    other: list[tuple[int, str, str, float]] = []  # (frame, subtask, kind, value)
    # queue entries: (frame, subtask asked, why: "own" | "onset" | "other", the onset when "onset", tile)
    buf: list[tuple[int, str, str, int, np.ndarray]] = []

    def flush() -> None:
        res = predict(critic, np.stack([e[-1] for e in buf]), [e[1] for e in buf], decode)
        for (f, g, why, onset, _), r in zip(buf, res, strict=True):
            p = r.p_aci if r.verdict.kind != "no_verdict" else 0.0
            if why == "other":
                other.append((f, g, r.verdict.kind, np.nan if r.verdict.value is None else r.verdict.value))
            elif why == "onset":
                asked[onset][f] = p
            else:
                kind[f] = r.verdict.kind
                p_aci[f] = p
                bin_value[f] = r.bin_value
                if r.verdict.value is not None:
                    value[f] = r.verdict.value
        buf.clear()

    for f, tile in enumerate(episode_tiles(ds, el.index, critic.recipe)):
        if el.subtask[f]:
            buf.append((f, str(el.subtask[f]), "own", -1, tile))
            if other_stride and f % other_stride == 0:
                buf.extend((f, g, "other", -1, tile) for g, v in el.other.items() if np.isfinite(v[f]))
        buf.extend((f, onset_subtask[o], "onset", o, tile) for o in extra.get(f, []))
        if len(buf) >= batch:
            flush()
    if buf:
        flush()
    onset_p = {seg.onset: np.array([asked[seg.onset].get(f, p_aci[f])
                                    for f in range(seg.start, min(el.length, seg.onset + recall_window + 1))])
               for seg in el.segments if seg.onset is not None}
    frames, subtasks, kinds, values = zip(*other, strict=True) if other else ((), (), (), ())
    answers = OtherAnswers(np.array(frames, dtype=int), tuple(subtasks), np.array(kinds, dtype=object),
                           np.array(values, dtype=float))
    return EpisodePredictions(el, kind, value, p_aci, bin_value, onset_p, decode.aci_threshold, answers)



def run_predictions(critic: M.CriticModel, ds: Any, labels: list[D.EpisodeLabels], progress: bool = True,
                    decode: DecodeConfig = DEFAULT_DECODE, other_stride: int = 5) -> list[EpisodePredictions]:
    """Predictions for every episode in ``labels``, with a progress bar (``predict_episode``)."""
    from tqdm import tqdm

    return [predict_episode(critic, ds, el, decode=decode, other_stride=other_stride)
            for el in tqdm(labels, desc="evaluating", unit="ep", disable=not progress)]
