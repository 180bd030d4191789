"""The Critic's tokenizer, built offline: a byte-level BPE trained on the prompt and the task's subtask strings,
wrapped as a ``BartTokenizer`` (Florence-2's tokenizer class), with the 101 bins and ``<aci>`` as single tokens.

The bins "0".."100" and ``<aci>`` are added with ``add_tokens`` (normal added tokens, not special ones) so that
decoding with ``skip_special_tokens`` keeps them. The image placeholder ``<image>`` is a special token.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass

from tokenizers import Tokenizer, models, pre_tokenizers, trainers
from transformers import BartTokenizer, PreTrainedTokenizerBase

from services.critic.backend import PROMPT
from trisystem import vocabulary
from trisystem.progress import ANOMALY_TOKEN, BINS

IMAGE_TOKEN = "<image>"
SPECIALS = ("<s>", "<pad>", "</s>", "<unk>", "<mask>", IMAGE_TOKEN)


def verdict_texts(bins: int = BINS) -> list[str]:
    """Every valid Critic output text: the bins "0".."bins-1", then ``<aci>``."""
    return [str(b) for b in range(bins)] + [ANOMALY_TOKEN]


def prompt_corpus(task: str = "arrange_tableware") -> list[str]:
    """The texts the tokenizer is trained on: the prompt for every subtask string of the task."""
    vocab = vocabulary.load(task)
    return [PROMPT.format(subtask=s) for s in vocab.all_texts]


def build_tokenizer(corpus: Iterable[str] | None = None, vocab_size: int = 512, bins: int = BINS) -> BartTokenizer:
    """Train a byte-level BPE on ``corpus`` (default: the task's prompts) and wrap it as a ``BartTokenizer``."""
    texts = list(prompt_corpus() if corpus is None else corpus)
    if not texts:
        raise ValueError("tokenizer corpus is empty")
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIALS[:5]),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    bpe.train_from_iterator(texts, trainer=trainer)
    # the trained merges are only exposed through the tokenizer's JSON form
    merges = [tuple(m) for m in json.loads(bpe.to_str())["model"]["merges"]]
    tok = BartTokenizer(vocab=bpe.get_vocab(), merges=merges)
    return add_critic_tokens(tok, bins)


def add_critic_tokens(tok: PreTrainedTokenizerBase, bins: int = BINS) -> PreTrainedTokenizerBase:
    """Make every verdict text a single token and add the image placeholder (also used for a real Florence-2
    tokenizer loaded from disk); ``ValueError`` if a verdict still splits."""
    if IMAGE_TOKEN not in tok.get_vocab():
        tok.add_special_tokens({"additional_special_tokens": [IMAGE_TOKEN]})
    missing = [t for t in verdict_texts(bins) if t not in tok.get_vocab()]
    tok.add_tokens(missing)
    check_verdict_tokens(tok, bins)
    return tok


@dataclass(frozen=True)
class VerdictTokens:
    """Token ids of the valid outputs: ``ids[b]`` is bin b, ``ids[-1]`` is ``<aci>``."""

    ids: tuple[int, ...]

    @property
    def aci(self) -> int:
        return self.ids[-1]


def verdict_tokens(tok: PreTrainedTokenizerBase, bins: int = BINS) -> VerdictTokens:
    """The single token id of every verdict text; ``ValueError`` naming a text that is not one token."""
    vocab = tok.get_vocab()
    ids = []
    for text in verdict_texts(bins):
        if text not in vocab:
            raise ValueError(f"verdict {text!r} is not a single token of this tokenizer")
        ids.append(vocab[text])
    return VerdictTokens(tuple(ids))


def check_verdict_tokens(tok: PreTrainedTokenizerBase, bins: int = BINS) -> None:
    """Every verdict text encodes to exactly its one token and decodes back to itself."""
    ids = verdict_tokens(tok, bins)
    for text, tid in zip(verdict_texts(bins), ids.ids, strict=True):
        enc = tok.encode(text, add_special_tokens=False)
        if enc != [tid]:
            raise ValueError(f"verdict {text!r} encodes to {enc}, expected the single token {tid}")
        dec = tok.decode([tid], skip_special_tokens=True)
        if dec.strip() != text:
            raise ValueError(f"token {tid} decodes to {dec!r}, expected {text!r}")


def image_token_id(tok: PreTrainedTokenizerBase) -> int:
    """The id of the image placeholder token."""
    return tok.convert_tokens_to_ids(IMAGE_TOKEN)
