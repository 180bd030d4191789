"""Turning the Critic's output into a verdict: constrained to a bin or ``<aci>``; anything else is ``no_verdict``.

Constrained decoding (the default) reads the first decoder step's distribution and keeps only the 102 verdict
tokens. It answers ``<aci>`` when that token holds at least ``aci_threshold`` of their probability (0.5 by default:
the more likely kind of verdict; ``calibrate`` may tune it on validation episodes), else a bin: the one nearest the
bins' expectation (``value="expected"``, the default: a model torn between two distant bins answers between them
instead of jumping to either; the README says what it measured), or the most likely one (``value="bin"``). It
refuses to pick when the model itself does not mean a verdict: if the probability
mass on the verdict tokens is below ``min_valid_mass`` (or the logits are not finite), the answer is ``no_verdict``
carrying the text the model preferred, so that it is reported rather than guessed. Free decoding (greedy, for a model
whose output format is not yet trusted) generates text and parses it with the same rule: exactly a bin or ``<aci>``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.critic.learned.model import CriticModel
from trisystem.progress import ANOMALY_TOKEN, BINS, bin_to_value, value_to_bin
from trisystem.verdict import Verdict

VALUES = ("bin", "expected")


@dataclass(frozen=True)
class DecodeConfig:
    """``constrained``: pick among verdict tokens; ``min_valid_mass``: below it, no verdict; ``aci_threshold``:
    the share of ``<aci>`` among the verdict tokens from which it is the answer; ``value``: the bin answered, the
    most likely (``bin``) or the nearest to the expectation (``expected``); ``max_new_tokens`` bounds free
    decoding."""

    constrained: bool = True
    min_valid_mass: float = 0.5
    aci_threshold: float = 0.5
    value: str = "expected"
    max_new_tokens: int = 4

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_valid_mass <= 1.0:
            raise ValueError(f"min_valid_mass must be in [0, 1], got {self.min_valid_mass}")
        if not 0.0 < self.aci_threshold <= 1.0:
            raise ValueError(f"aci_threshold must be in (0, 1], got {self.aci_threshold}")
        if self.max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {self.max_new_tokens}")
        if self.value not in VALUES:
            raise ValueError(f"value must be one of {VALUES}, got {self.value!r}")


DEFAULT_DECODE = DecodeConfig()


@dataclass(frozen=True)
class Decoded:
    """A verdict and what it was read from: mass on verdict tokens, probability of ``<aci>`` among them, and the
    expected value over the bins (diagnostics for evaluation and calibration)."""

    verdict: Verdict
    valid_mass: float
    p_aci: float
    expected_value: float
    bin_value: float = float("nan")  # V of the most likely bin, whatever the verdict


def parse_verdict(text: str, bins: int = BINS) -> Verdict:
    """The verdict a text stands for: exactly ``<aci>`` or a bin "0".."bins-1" (surrounding spaces ignored);
    any other text is ``no_verdict`` with the text kept."""
    t = text.strip()
    if t == ANOMALY_TOKEN:
        return Verdict(kind="anomaly", text=t)
    if t.isascii() and t.isdigit() and (t == "0" or not t.startswith("0")) and int(t) < bins:
        b = int(t)
        return Verdict(kind="progress", text=t, value=bin_to_value(b, bins), bin=b)
    return Verdict(kind="no_verdict", text=text)


def decode_logits(critic: CriticModel, logits: torch.Tensor, config: DecodeConfig = DecodeConfig()) -> list[Decoded]:
    """Constrained verdicts from first-step logits of shape (N, vocab)."""
    ids = torch.tensor(critic.verdicts.ids)
    bins = len(ids) - 1
    logits = logits.float()
    out = []
    for row in logits:
        if not torch.isfinite(row).all():
            out.append(Decoded(Verdict(kind="no_verdict", text="<non-finite logits>"), 0.0, 0.0, float("nan")))
            continue
        probs = torch.softmax(row, dim=-1)
        valid = probs[ids]
        mass = float(valid.sum())
        sub = valid / valid.sum().clamp_min(1e-30)
        p_aci = float(sub[-1])
        pb = sub[:-1] / sub[:-1].sum().clamp_min(1e-30)
        expected = float((pb * torch.linspace(-1.0, 0.0, bins)).sum())
        if mass < config.min_valid_mass:
            top = critic.tokenizer.decode([int(row.argmax())], skip_special_tokens=False)
            out.append(Decoded(Verdict(kind="no_verdict", text=top), mass, p_aci, expected))
            continue
        # the verdict's kind first, then its bin: the bins share the progress mass between them, so a plain argmax
        # over all 102 tokens would let a minority <aci> win whenever the model is unsure which bin it is
        top_bin = int(valid[:-1].argmax())
        answer = top_bin if config.value == "bin" else value_to_bin(expected, bins)
        best = int(ids[-1]) if p_aci >= config.aci_threshold else int(ids[answer])
        text = critic.tokenizer.convert_ids_to_tokens(best)
        out.append(Decoded(parse_verdict(text, bins), mass, p_aci, expected, bin_to_value(top_bin, bins)))
    return out


@torch.inference_mode()
def predict(critic: CriticModel, tiles: np.ndarray, subtasks: list[str],
            config: DecodeConfig = DecodeConfig()) -> list[Decoded]:
    """Verdicts for a batch of tiled images and their subtasks."""
    inputs = critic.batch_inputs(tiles, subtasks)
    if config.constrained:
        start = torch.full((len(subtasks), 1), critic.decoder_start_id, dtype=torch.long)
        logits = critic.model(**inputs, decoder_input_ids=start).logits[:, 0, :]
        return decode_logits(critic, logits, config)
    gen = critic.model.generate(**inputs, max_new_tokens=config.max_new_tokens, do_sample=False, num_beams=1)
    texts = critic.tokenizer.batch_decode(gen, skip_special_tokens=True)
    bins = len(critic.verdicts.ids) - 1
    return [Decoded(parse_verdict(t, bins), float("nan"), float("nan"), float("nan")) for t in texts]
