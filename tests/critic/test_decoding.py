"""Constrained decoding only ever yields a bin, <aci> or an explicit no_verdict."""

import math

import pytest
import torch

from services.critic.learned import model as M
from services.critic.learned.decoding import DecodeConfig, decode_logits, parse_verdict
from trisystem.progress import ANOMALY_TOKEN


def test_parse_verdict():
    assert parse_verdict("100").kind == "progress" and parse_verdict("100").value == 0.0
    assert parse_verdict(" 0 ").bin == 0 and parse_verdict("0").value == -1.0
    assert parse_verdict(ANOMALY_TOKEN).kind == "anomaly"
    for bad in ("101", "-1", "007", "5.5", "fifty", "", "<aci> 5", "٣"):
        v = parse_verdict(bad)
        assert v.kind == "no_verdict" and v.text == bad and v.value is None


def test_constrained_decoding_never_invalid():
    critic = M.build(M.get_recipe("tiny", view_size=32))
    vocab = len(critic.tokenizer)
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(300, vocab, generator=gen) * 8
    logits[:100, 5] += 50  # the model prefers a non-verdict token: reported as no_verdict, with its text
    logits[100:110, critic.verdicts.aci] += 50
    out = decode_logits(critic, logits, DecodeConfig(min_valid_mass=0.5))
    for d in out:
        v = d.verdict
        assert v.kind in ("progress", "anomaly", "no_verdict")
        if v.kind == "progress":
            assert v.bin is not None and 0 <= v.bin <= 100 and math.isclose(v.value, v.bin / 100 - 1)
            assert v.text == str(v.bin)
        elif v.kind == "anomaly":
            assert v.text == ANOMALY_TOKEN and v.value is None
    assert all(d.verdict.kind == "no_verdict" and d.valid_mass < 0.5 for d in out[:100])
    assert all(d.verdict.kind == "anomaly" for d in out[100:110])
    forced = decode_logits(critic, logits[:100], DecodeConfig(min_valid_mass=0.0))
    assert all(d.verdict.kind in ("progress", "anomaly") for d in forced)


def test_non_finite_logits_are_no_verdict():
    critic = M.build(M.get_recipe("tiny", view_size=32))
    logits = torch.zeros(2, len(critic.tokenizer))
    logits[0, 3] = float("nan")
    logits[1, 4] = float("inf")
    assert [d.verdict.kind for d in decode_logits(critic, logits)] == ["no_verdict", "no_verdict"]


def test_expected_value_answers_between_two_distant_bins():
    critic = M.build(M.get_recipe("tiny", view_size=32))
    ids = critic.verdicts.ids
    logits = torch.full((1, len(critic.tokenizer)), -30.0)
    logits[0, ids[22]] = 10.2  # bin 22 (V = -0.78) slightly more likely than bin 99 (V = -0.01)
    logits[0, ids[99]] = 10.0
    (by_bin,) = decode_logits(critic, logits, DecodeConfig(value="bin"))
    (by_mean,) = decode_logits(critic, logits, DecodeConfig(value="expected"))
    assert by_bin.verdict.bin == 22
    assert by_mean.verdict.bin == round(100 * (1 + by_mean.expected_value)) and 55 <= by_mean.verdict.bin <= 60
    assert by_mean.verdict.text == str(by_mean.verdict.bin)


def test_value_must_be_a_known_rule():
    with pytest.raises(ValueError, match="value"):
        DecodeConfig(value="median")
