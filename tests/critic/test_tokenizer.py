"""The offline tokenizer holds every bin and <aci> as one token, and survives a save/load round trip."""

from transformers import AutoTokenizer

from services.critic.backend import PROMPT
from services.critic.learned.tokenizer import build_tokenizer, check_verdict_tokens, verdict_texts, verdict_tokens
from trisystem import vocabulary


def test_every_verdict_round_trips(tmp_path):
    tok = build_tokenizer()
    ids = verdict_tokens(tok)
    assert len(set(ids.ids)) == 102
    for text, tid in zip(verdict_texts(), ids.ids, strict=True):
        assert tok.encode(text, add_special_tokens=False) == [tid]
        assert tok.decode([tid], skip_special_tokens=True) == text
    tok.save_pretrained(tmp_path)
    again = AutoTokenizer.from_pretrained(tmp_path)
    check_verdict_tokens(again)
    assert verdict_tokens(again) == ids


def test_prompts_tokenize_compactly():
    tok = build_tokenizer()
    for s in vocabulary.load().all_texts:
        ids = tok(PROMPT.format(subtask=s))["input_ids"]
        assert tok.decode(ids, skip_special_tokens=True) == PROMPT.format(subtask=s)
        assert len(ids) <= 24  # the subtask words are whole tokens, not bytes
