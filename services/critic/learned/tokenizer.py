"""The Critic's tokenizer: the toolkit's offline BPE (``services.common.learned.tokenizer``) trained on the prompt
for every subtask string of the task, with the 101 bins "0".."100" and ``<aci>`` as single tokens."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from transformers import BartTokenizer, PreTrainedTokenizerBase

from services.common.learned.tokenizer import (
    add_image_token,
    add_single_tokens,
    check_single_tokens,
    single_token_ids,
    train_bpe,
)
from services.critic.backend import PROMPT
from trisystem import vocabulary
from trisystem.progress import ANOMALY_TOKEN, BINS


def verdict_texts(bins: int = BINS) -> list[str]:
    """Every valid Critic output text: the bins "0".."bins-1", then ``<aci>``."""
    return [str(b) for b in range(bins)] + [ANOMALY_TOKEN]


def prompt_corpus(task: str = "arrange_tableware") -> list[str]:
    """The texts the tokenizer is trained on: the prompt for every subtask string of the task."""
    vocab = vocabulary.load(task)
    return [PROMPT.format(subtask=s) for s in vocab.all_texts]


def build_tokenizer(corpus: Iterable[str] | None = None, vocab_size: int = 512, bins: int = BINS) -> BartTokenizer:
    """Train a byte-level BPE on ``corpus`` (default: the task's prompts), with the verdict tokens."""
    tok = train_bpe(prompt_corpus() if corpus is None else corpus, vocab_size)
    return add_critic_tokens(tok, bins)


def add_critic_tokens(tok: PreTrainedTokenizerBase, bins: int = BINS) -> PreTrainedTokenizerBase:
    """Add the image placeholder and make every verdict text a single token (also for a real Florence-2 tokenizer
    loaded from disk); ``ValueError`` if a verdict still splits."""
    add_image_token(tok)
    add_single_tokens(tok, verdict_texts(bins))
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
    return VerdictTokens(single_token_ids(tok, verdict_texts(bins)))


def check_verdict_tokens(tok: PreTrainedTokenizerBase, bins: int = BINS) -> None:
    """Every verdict text encodes to exactly its one token and decodes back to itself."""
    check_single_tokens(tok, verdict_texts(bins))
