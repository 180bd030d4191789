"""Tokenizers built offline (no hub): a byte-level BPE trained on a model's own prompts and answers, wrapped as a
``BartTokenizer`` (Florence-2's tokenizer class), plus the image placeholder and single-token answers.

Answers that must be one token each (the Critic's bins and ``<aci>``, say) are added with ``add_tokens`` as normal
added tokens, not special ones, so that decoding with ``skip_special_tokens`` keeps them. The image placeholder
``<image>`` is a special token.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence

from tokenizers import Tokenizer, models, pre_tokenizers, trainers
from transformers import BartTokenizer, PreTrainedTokenizerBase

IMAGE_TOKEN = "<image>"
SPECIALS = ("<s>", "<pad>", "</s>", "<unk>", "<mask>")


def train_bpe(corpus: Iterable[str], vocab_size: int = 512) -> BartTokenizer:
    """A byte-level BPE trained on ``corpus``, wrapped as a ``BartTokenizer``, with the image placeholder."""
    texts = list(corpus)
    if not texts:
        raise ValueError("tokenizer corpus is empty")
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIALS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    bpe.train_from_iterator(texts, trainer=trainer)
    # the trained merges are only exposed through the tokenizer's JSON form
    merges = [tuple(m) for m in json.loads(bpe.to_str())["model"]["merges"]]
    return BartTokenizer(vocab=bpe.get_vocab(), merges=merges)


def add_image_token(tok: PreTrainedTokenizerBase) -> None:
    """Add the image placeholder as a special token (a real Florence-2 tokenizer loaded from disk lacks it)."""
    if IMAGE_TOKEN not in tok.get_vocab():
        tok.add_special_tokens({"additional_special_tokens": [IMAGE_TOKEN]})


def add_single_tokens(tok: PreTrainedTokenizerBase, texts: Sequence[str]) -> None:
    """Make each of ``texts`` one token of ``tok``; ``ValueError`` if one still does not round-trip as one."""
    tok.add_tokens([t for t in texts if t not in tok.get_vocab()])
    check_single_tokens(tok, texts)


def single_token_ids(tok: PreTrainedTokenizerBase, texts: Sequence[str]) -> tuple[int, ...]:
    """The one token id of each text; ``ValueError`` naming a text that is not a single token."""
    vocab = tok.get_vocab()
    ids = []
    for text in texts:
        if text not in vocab:
            raise ValueError(f"{text!r} is not a single token of this tokenizer")
        ids.append(vocab[text])
    return tuple(ids)


def check_single_tokens(tok: PreTrainedTokenizerBase, texts: Sequence[str]) -> None:
    """Every text encodes to exactly its one token and decodes back to itself."""
    for text, tid in zip(texts, single_token_ids(tok, texts), strict=True):
        enc = tok.encode(text, add_special_tokens=False)
        if enc != [tid]:
            raise ValueError(f"{text!r} encodes to {enc}, expected the single token {tid}")
        dec = tok.decode([tid], skip_special_tokens=True)
        if dec.strip() != text:
            raise ValueError(f"token {tid} decodes to {dec!r}, expected {text!r}")


def image_token_id(tok: PreTrainedTokenizerBase) -> int:
    """The id of the image placeholder token."""
    return tok.convert_tokens_to_ids(IMAGE_TOKEN)
