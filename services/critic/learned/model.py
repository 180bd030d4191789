"""The Critic model: Florence-2 through transformers' native classes, built from a config (no hub), in two recipes.

How the three cameras enter the model: each view is cropped (the recipe's ``crops``; ``tiny`` cuts the top camera's
wall, ``trisystem.views.TABLE_CROPS``), resized to ``view_size``² and the views are tiled side by side, in the fixed
order ``cam_high | cam_left_wrist | cam_right_wrist``, into one ``view_size x 3*view_size`` image. The
model, its construction and its input path are the toolkit's (``services.common.learned.florence2``); the other
layouts (a 2x2 grid, three separate passes) are timed by ``services/critic/learned/bench.py``.

The encoder input is ``<image>``×(image tokens) followed by the tokenized prompt "Evaluate the progress for task: g";
the target is one verdict token (a bin "0".."100" or ``<aci>``) then ``</s>``.

Recipes:
- ``tiny``: a ≈1.8 M-parameter Florence-2 (4 DaViT stages of width 32..128, 2+2 BART layers of width 128) on three
  64² views; trained from scratch on twin recordings, every weight trained.
- ``base``: Florence-2-base dimensions (DaViT (128, 256, 512, 1024) × depths (1, 1, 9, 1), BART 6+6 layers of width
  768); loads real weights from a local directory when given one; the paper's recipe: vision tower frozen, language
  and projection layers trained, AdamW lr 1e-6 with linear decay and no warm-up, 50 epochs, batch 64.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import Florence2ForConditionalGeneration, PreTrainedTokenizerBase

from services.common.learned import checkpoint, florence2
from services.common.learned.florence2 import EncoderInputs, ModelRecipe
from services.common.learned.training import OptimConfig
from services.critic.backend import PROMPT
from services.critic.learned.tokenizer import add_critic_tokens, build_tokenizer, verdict_tokens
from trisystem.views import TABLE_CROPS

META_FILE = "critic.json"


@dataclass(frozen=True)
class TrainConfig(OptimConfig):
    """The toolkit's optimizer and schedule, and the Critic's sampling and target settings."""

    frame_stride: int = 2  # train on every n-th frame of an episode (neighbouring frames are near duplicates)
    augment: bool = True
    bin_sigma: float = 0.0  # > 0: soft bin targets, a Gaussian over neighbouring bins; 0 = plain cross-entropy
    # > 0: every n-th labeled frame is also asked about one subtask that is not running there (labels.py
    # ``other_subtask_values``); 0 = the paper's labels only
    other_stride: int = 0


@dataclass(frozen=True, kw_only=True)
class Recipe(ModelRecipe):
    """Everything that defines a Critic model: the toolkit's views and sizes, and the Critic's training defaults."""

    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def from_json(raw: dict[str, Any]) -> Recipe:
        fields = ModelRecipe.fields_from_json(raw)
        fields["train"] = TrainConfig(**fields.get("train", {}))
        return Recipe(**fields)


TINY = Recipe(
    name="tiny",
    view_size=64,  # 96² doubles the cost of a training step on this CPU (the DaViT stages dominate)
    vision=dict(depths=(1, 1, 1, 1), embed_dim=(32, 64, 96, 128), num_heads=(1, 2, 3, 4), num_groups=(1, 2, 3, 4),
                window_size=6, drop_path_rate=0.0, projection_dim=128),
    text=dict(d_model=128, encoder_layers=2, decoder_layers=2, encoder_attention_heads=4, decoder_attention_heads=4,
              encoder_ffn_dim=256, decoder_ffn_dim=256, max_position_embeddings=128, dropout=0.0,
              attention_dropout=0.0, activation_dropout=0.0),
    train=TrainConfig(bin_sigma=1.5),
    crops=TABLE_CROPS,
    tie_embeddings=False,
    text_init_std=0.08,
)

BASE = Recipe(
    name="base",
    view_size=224,
    vision=dict(depths=(1, 1, 9, 1), embed_dim=(128, 256, 512, 1024), num_heads=(4, 8, 16, 32),
                num_groups=(4, 8, 16, 32), window_size=12, drop_path_rate=0.1, projection_dim=768),
    text=dict(d_model=768, encoder_layers=6, decoder_layers=6, encoder_attention_heads=12, decoder_attention_heads=12,
              encoder_ffn_dim=3072, decoder_ffn_dim=3072, max_position_embeddings=1024, dropout=0.1,
              attention_dropout=0.1, activation_dropout=0.0),
    train=TrainConfig(lr=1e-6, weight_decay=0.01, epochs=50, batch_size=64, warmup_frac=0.0, schedule="linear",
                      freeze_vision=True, frame_stride=1, augment=False),
)

RECIPES: dict[str, Recipe] = {"tiny": TINY, "base": BASE}


def get_recipe(name: str, **overrides: Any) -> Recipe:
    """A recipe by name with top-level fields replaced (``weights_dir=...``, ``view_size=...``)."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; available: {sorted(RECIPES)}")
    return dataclasses.replace(RECIPES[name], **overrides)


class CriticModel:
    """A Florence-2 model, its tokenizer and recipe, and the critic's input/target formatting."""

    def __init__(self, model: Florence2ForConditionalGeneration, tokenizer: PreTrainedTokenizerBase, recipe: Recipe):
        self.model = model
        self.tokenizer = tokenizer
        self.recipe = recipe
        self.verdicts = verdict_tokens(tokenizer)
        self.inputs = EncoderInputs(model, tokenizer, recipe)
        self.image_token_id = self.inputs.image_token_id
        self.n_image_tokens = self.inputs.n_image_tokens

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of the tiled input image."""
        return self.recipe.image_shape

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.eos_token_id)

    @property
    def decoder_start_id(self) -> int:
        return int(self.model.config.text_config.decoder_start_token_id)

    def num_parameters(self) -> int:
        return florence2.num_parameters(self.model)

    # --- inputs -------------------------------------------------------------------------------------------------
    def tile(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """The three camera frames cropped, resized and tiled into one ``view x 3*view`` uint8 RGB image."""
        return self.recipe.tile(images)

    def prompt_ids(self, subtask: str) -> list[int]:
        """Encoder input ids for ``subtask``: image placeholders, then the tokenized prompt."""
        return self.inputs.prompt_ids(PROMPT.format(subtask=subtask))

    def batch_inputs(self, tiles: np.ndarray, subtasks: list[str]) -> dict[str, torch.Tensor]:
        """Model inputs for a batch of tiled images (N, H, W, 3) uint8 and their subtasks (padded on the right)."""
        return self.inputs.batch(tiles, [PROMPT.format(subtask=s) for s in subtasks])

    def target_ids(self, texts: list[str]) -> torch.Tensor:
        """Targets (N, 2): the verdict token then ``</s>``; ``ValueError`` for a text that is not a verdict."""
        vocab = self.tokenizer.get_vocab()
        out = []
        for t in texts:
            if t not in vocab or vocab[t] not in self.verdicts.ids:
                raise ValueError(f"target {t!r} is not a bin or <aci>")
            out.append([vocab[t], self.eos_id])
        return torch.tensor(out, dtype=torch.long)

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        """Everything, or everything but the vision tower when the recipe freezes it."""
        return florence2.trainable_parameters(self.model, self.recipe.train.freeze_vision)

    def save(self, out: Path, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint: weights, config, tokenizer and ``critic.json`` (recipe + extra)."""
        checkpoint.save(out, self.model, self.tokenizer, META_FILE, {"recipe": self.recipe.to_json(), **(extra or {})})


def build(recipe: Recipe, seed: int = 0) -> CriticModel:
    """A new Critic for ``recipe``: random weights from its config, or real weights from ``recipe.weights_dir``."""
    if recipe.weights_dir:
        model, tok = florence2.load_weights_dir(recipe.weights_dir)
        add_critic_tokens(tok)
        florence2.fit_embeddings(model, tok)
        return CriticModel(model, tok, recipe)
    torch.manual_seed(seed)
    tok = build_tokenizer()
    return CriticModel(florence2.build_model(recipe, tok, seed), tok, recipe)


def load(path: Path | str) -> CriticModel:
    """A trained Critic from a checkpoint directory written by ``CriticModel.save``."""
    recipe = Recipe.from_json(checkpoint.read_meta(path, META_FILE, "Critic")["recipe"])
    model, tok = florence2.load_trained(path)
    return CriticModel(model, tok, recipe)


EXPORT_FILES = (META_FILE, "metrics.json", "calibration.json")
