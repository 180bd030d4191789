"""Florence-2 through transformers' native classes, built from a recipe (no hub) or loaded from a local directory.

A ``ModelRecipe`` fixes how the cameras enter the model and the model's sizes. The cameras are cropped (``crops``),
resized to ``view_size``² and tiled side by side in the recipe's camera order into one ``view_size x
n*view_size`` image: Florence-2's single-image path stays untouched (one DaViT pass, one set of image tokens; the
learned 2-D position embedding tells the views apart). ``weights_dir`` names a local directory with real weights
(``config.json`` + safetensors); without it the model is built from the recipe's configs with random weights.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import (
    AutoTokenizer,
    BartConfig,
    Florence2Config,
    Florence2ForConditionalGeneration,
    Florence2VisionConfig,
    PreTrainedTokenizerBase,
)

from services.common.learned.tiles import ViewSpec
from services.common.learned.tokenizer import image_token_id
from trisystem.views import CAMERAS, check_box

IMAGE_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)  # Florence-2's (ImageNet) normalization
IMAGE_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True, kw_only=True)
class ModelRecipe(ViewSpec):
    """The views and sizes of a Florence-2 model (a learned backend's recipe adds its training defaults)."""

    name: str
    vision: dict[str, Any]
    text: dict[str, Any]
    tie_embeddings: bool = True
    # std of the language model's initial weights when built from scratch; None keeps transformers' 0.02. A 2-layer
    # BART at 0.02 sits for hundreds of steps on a plateau where cross-attention ignores the image tokens (measured
    # on the Critic's overfit test: still at chance after 200 steps; with 0.08 and untied embeddings it fits in 40).
    text_init_std: float | None = None
    weights_dir: str = ""  # a local directory with real Florence-2 weights (config.json + safetensors)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def fields_from_json(raw: dict[str, Any]) -> dict[str, Any]:
        """The constructor arguments stored by ``to_json`` (tuples and crop boxes restored)."""
        raw = dict(raw)
        raw["cameras"] = tuple(raw.get("cameras", CAMERAS))
        raw["crops"] = {c: check_box(b) for c, b in raw.get("crops", {}).items()}
        return raw


def to_pixels(tiles: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> normalized float32 (N, 3, H, W)."""
    x = torch.from_numpy(np.ascontiguousarray(tiles)).float().div_(255.0)
    x = (x - torch.from_numpy(IMAGE_MEAN)) / torch.from_numpy(IMAGE_STD)
    return x.permute(0, 3, 1, 2).contiguous()


class EncoderInputs:
    """A Florence-2 model's encoder inputs: the image placeholders, then a tokenized prompt, right-padded into a
    batch with the pixels of the tiled views (the prompts' ids are cached: a model sees few distinct ones)."""

    def __init__(self, model: Florence2ForConditionalGeneration, tokenizer: PreTrainedTokenizerBase,
                 recipe: ModelRecipe) -> None:
        self.tokenizer = tokenizer
        self.image_shape = recipe.image_shape
        self.image_token_id = int(model.config.image_token_id)
        self.n_image_tokens = num_image_tokens(model.config.vision_config, *self.image_shape)
        self._cache: dict[str, list[int]] = {}

    def prompt_ids(self, prompt: str) -> list[int]:
        """Image placeholders, then the tokenized ``prompt``."""
        ids = self._cache.get(prompt)
        if ids is None:
            ids = [self.image_token_id] * self.n_image_tokens + self.tokenizer(prompt)["input_ids"]
            self._cache[prompt] = ids
        return ids

    def batch(self, tiles: np.ndarray, prompts: list[str]) -> dict[str, torch.Tensor]:
        """Model inputs for tiled images (N, H, W, 3) uint8 and their prompts."""
        if tiles.ndim != 4 or tiles.shape[1:] != (*self.image_shape, 3):
            raise ValueError(f"tiles must be (N, {self.image_shape[0]}, {self.image_shape[1]}, 3), got {tiles.shape}")
        if len(prompts) != len(tiles):
            raise ValueError(f"{len(tiles)} images but {len(prompts)} prompts")
        rows = [self.prompt_ids(p) for p in prompts]
        width = max(len(r) for r in rows)
        ids = torch.full((len(rows), width), int(self.tokenizer.pad_token_id), dtype=torch.long)
        mask = torch.zeros((len(rows), width), dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
            mask[i, : len(r)] = 1
        return {"input_ids": ids, "attention_mask": mask, "pixel_values": to_pixels(tiles)}


@torch.inference_mode()
def answer_log_likelihoods(model: Florence2ForConditionalGeneration, inputs: dict[str, torch.Tensor],
                           answers: list[list[int]], decoder_start_id: int) -> torch.Tensor:
    """(N, C): the total log-probability of each candidate answer (token ids, ending in ``</s>``) for each of the
    N encoder inputs, by teacher forcing. The vision tower and the encoder run once per input; only the decoder
    runs once per (input, answer)."""
    from transformers.modeling_outputs import BaseModelOutput

    enc = model(**inputs, decoder_input_ids=torch.full((len(inputs["input_ids"]), 1), decoder_start_id)
                ).encoder_last_hidden_state
    n, c = enc.shape[0], len(answers)
    width = max(len(a) for a in answers)
    targets = torch.full((c, width), -1, dtype=torch.long)
    for i, a in enumerate(answers):
        targets[i, : len(a)] = torch.tensor(a)
    dec_in = torch.cat([torch.full((c, 1), decoder_start_id), targets[:, :-1].clamp_min(0)], dim=1)
    out = model(encoder_outputs=BaseModelOutput(last_hidden_state=enc.repeat_interleave(c, 0)),
                attention_mask=inputs["attention_mask"].repeat_interleave(c, 0),
                decoder_input_ids=dec_in.repeat(n, 1)).logits.float()
    logp = torch.log_softmax(out, dim=-1)
    t = targets.repeat(n, 1)
    picked = logp.gather(2, t.clamp_min(0)[..., None])[..., 0] * (t >= 0)
    return picked.sum(1).reshape(n, c)


def _conv_out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def num_image_tokens(vision: Florence2VisionConfig, height: int, width: int) -> int:
    """How many tokens Florence-2's projector makes of an image: the final feature map's cells plus one pooled."""
    for k, s, p in zip(vision.patch_size, vision.patch_stride, vision.patch_padding, strict=True):
        height, width = _conv_out(height, k, s, p), _conv_out(width, k, s, p)
    return height * width + 1


def florence2_config(recipe: ModelRecipe, tokenizer: PreTrainedTokenizerBase) -> Florence2Config:
    """A Florence-2 config for ``recipe`` whose vocabulary is ``tokenizer``'s."""
    vision = Florence2VisionConfig(**recipe.vision)
    text = BartConfig(vocab_size=len(tokenizer), pad_token_id=tokenizer.pad_token_id,
                      bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                      decoder_start_token_id=tokenizer.eos_token_id, forced_eos_token_id=tokenizer.eos_token_id,
                      scale_embedding=False, **recipe.text)
    return Florence2Config(vision_config=vision, text_config=text, image_token_id=image_token_id(tokenizer),
                           tie_word_embeddings=recipe.tie_embeddings)


def build_model(recipe: ModelRecipe, tokenizer: PreTrainedTokenizerBase, seed: int = 0
                ) -> Florence2ForConditionalGeneration:
    """A Florence-2 with random weights from ``recipe``'s configs (seeded), its vocabulary ``tokenizer``'s."""
    torch.manual_seed(seed)
    model = Florence2ForConditionalGeneration(florence2_config(recipe, tokenizer))
    if recipe.text_init_std is not None:
        _init_language(model, recipe.text_init_std)
    return model


def _init_language(model: Florence2ForConditionalGeneration, std: float) -> None:
    """Re-draw the language model's (and an untied head's) linear and embedding weights with ``std``."""
    modules = list(model.model.language_model.modules())
    if not model.config.tie_word_embeddings:
        modules.append(model.lm_head)
    with torch.no_grad():
        for m in modules:
            if isinstance(m, (torch.nn.Linear, torch.nn.Embedding)):
                m.weight.normal_(0.0, std)
                if isinstance(m, torch.nn.Embedding) and m.padding_idx is not None:
                    m.weight[m.padding_idx].zero_()


def load_weights_dir(weights_dir: str | Path) -> tuple[Florence2ForConditionalGeneration, PreTrainedTokenizerBase]:
    """Real Florence-2 weights and tokenizer from a local directory; ``FileNotFoundError`` naming what is missing."""
    path = Path(weights_dir)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"no Florence-2 config.json in weights_dir {path}")
    model = Florence2ForConditionalGeneration.from_pretrained(path, local_files_only=True)
    return model, AutoTokenizer.from_pretrained(path, local_files_only=True)


def fit_embeddings(model: Florence2ForConditionalGeneration, tokenizer: PreTrainedTokenizerBase) -> None:
    """Grow the embeddings when tokens were added to a loaded tokenizer."""
    if len(tokenizer) > model.get_input_embeddings().num_embeddings:
        model.resize_token_embeddings(len(tokenizer))


def load_trained(path: str | Path) -> tuple[Florence2ForConditionalGeneration, PreTrainedTokenizerBase]:
    """A trained model and its tokenizer from a checkpoint directory, in float32 whatever the stored precision
    (shipped checkpoints are stored in float16), in eval mode."""
    model = Florence2ForConditionalGeneration.from_pretrained(path, local_files_only=True, dtype=torch.float32)
    model.eval()
    return model, AutoTokenizer.from_pretrained(path, local_files_only=True)


def trainable_parameters(model: Florence2ForConditionalGeneration, freeze_vision: bool) -> list[torch.nn.Parameter]:
    """The parameters to train: everything, or everything but the vision tower when it is frozen."""
    model.model.vision_tower.requires_grad_(not freeze_vision)
    return [p for p in model.parameters() if p.requires_grad]


def num_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
