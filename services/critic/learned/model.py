"""The Critic model: Florence-2 through transformers' native classes, built from a config (no hub), in two recipes.

How the three cameras enter the model: each view is cropped (the recipe's ``crops``; ``tiny`` cuts the top camera's
wall, ``trisystem.views.TABLE_CROPS``), resized to ``view_size``² and the views are tiled side by side, in the fixed
order ``cam_high | cam_left_wrist | cam_right_wrist``, into one ``view_size x 3*view_size`` image. That
keeps Florence-2's single-image path untouched (one DaViT pass, one set of image tokens, the learned 2-D position
embedding tells the views apart) with one vision pass. The alternatives (a 2x2 grid, three separate passes with
concatenated tokens) are timed by ``services/critic/learned/bench.py``; figures in ``README.md``.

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
import hashlib
import json
from dataclasses import dataclass, field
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

from services.critic.backend import PROMPT
from services.critic.learned.tokenizer import add_critic_tokens, build_tokenizer, image_token_id, verdict_tokens
from trisystem.views import CAMERAS, TABLE_CROPS, Box, check_box, tile_views

IMAGE_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)  # Florence-2's (ImageNet) normalization
IMAGE_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class TrainConfig:
    """Optimizer and schedule of a recipe."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    epochs: int = 8
    batch_size: int = 32
    warmup_frac: float = 0.05
    schedule: str = "cosine"  # "cosine" or "linear" (decay to 0 over all steps)
    freeze_vision: bool = False
    grad_clip: float = 1.0
    frame_stride: int = 2  # train on every n-th frame of an episode (neighbouring frames are near duplicates)
    augment: bool = True
    bin_sigma: float = 0.0  # > 0: soft bin targets, a Gaussian over neighbouring bins; 0 = plain cross-entropy
    # > 0: every n-th labeled frame is also asked about one subtask that is not running there (labels.py
    # ``other_subtask_values``); 0 = the paper's labels only
    other_stride: int = 0


@dataclass(frozen=True)
class Recipe:
    """Everything that defines a Critic model: views, vision tower, language model, training defaults."""

    name: str
    view_size: int
    vision: dict[str, Any]
    text: dict[str, Any]
    train: TrainConfig = field(default_factory=TrainConfig)
    cameras: tuple[str, ...] = CAMERAS
    crops: dict[str, Box] = field(default_factory=dict)  # per camera, kept before resizing (trisystem.views)
    tie_embeddings: bool = True
    # std of the language model's initial weights when built from scratch; None keeps transformers' 0.02. A 2-layer
    # BART at 0.02 sits for hundreds of steps on a plateau where cross-attention ignores the image tokens (measured
    # on the overfit test: still at chance after 200 steps; with 0.08 and untied embeddings it fits in 40).
    text_init_std: float | None = None
    weights_dir: str = ""  # base: a local directory with real Florence-2 weights (config.json + safetensors)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(raw: dict[str, Any]) -> Recipe:
        raw = dict(raw)
        raw["train"] = TrainConfig(**raw.get("train", {}))
        raw["cameras"] = tuple(raw.get("cameras", CAMERAS))
        raw["crops"] = {c: check_box(b) for c, b in raw.get("crops", {}).items()}
        return Recipe(**raw)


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


def _conv_out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def num_image_tokens(vision: Florence2VisionConfig, height: int, width: int) -> int:
    """How many tokens Florence-2's projector makes of an image: the final feature map's cells plus one pooled."""
    for k, s, p in zip(vision.patch_size, vision.patch_stride, vision.patch_padding, strict=True):
        height, width = _conv_out(height, k, s, p), _conv_out(width, k, s, p)
    return height * width + 1


class CriticModel:
    """A Florence-2 model, its tokenizer and recipe, and the critic's input/target formatting."""

    def __init__(self, model: Florence2ForConditionalGeneration, tokenizer: PreTrainedTokenizerBase, recipe: Recipe):
        self.model = model
        self.tokenizer = tokenizer
        self.recipe = recipe
        self.verdicts = verdict_tokens(tokenizer)
        self.image_token_id = int(model.config.image_token_id)
        h, w = self.image_shape
        self.n_image_tokens = num_image_tokens(model.config.vision_config, h, w)
        self._prompt_cache: dict[str, list[int]] = {}

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of the tiled input image."""
        return self.recipe.view_size, self.recipe.view_size * len(self.recipe.cameras)

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.eos_token_id)

    @property
    def decoder_start_id(self) -> int:
        return int(self.model.config.text_config.decoder_start_token_id)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    # --- inputs -------------------------------------------------------------------------------------------------
    def tile(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """The three camera frames cropped, resized and tiled into one ``view x 3*view`` uint8 RGB image."""
        return tile_views(images, self.recipe.cameras, self.recipe.view_size, self.recipe.crops)

    def prompt_ids(self, subtask: str) -> list[int]:
        """Encoder input ids for ``subtask``: image placeholders, then the tokenized prompt."""
        ids = self._prompt_cache.get(subtask)
        if ids is None:
            ids = [self.image_token_id] * self.n_image_tokens + self.tokenizer(PROMPT.format(subtask=subtask))[
                "input_ids"]
            self._prompt_cache[subtask] = ids
        return ids

    def batch_inputs(self, tiles: np.ndarray, subtasks: list[str]) -> dict[str, torch.Tensor]:
        """Model inputs for a batch of tiled images (N, H, W, 3) uint8 and their subtasks (padded on the right)."""
        if tiles.ndim != 4 or tiles.shape[1:] != (*self.image_shape, 3):
            raise ValueError(f"tiles must be (N, {self.image_shape[0]}, {self.image_shape[1]}, 3), got {tiles.shape}")
        if len(subtasks) != len(tiles):
            raise ValueError(f"{len(tiles)} images but {len(subtasks)} subtasks")
        rows = [self.prompt_ids(s) for s in subtasks]
        width = max(len(r) for r in rows)
        pad = int(self.tokenizer.pad_token_id)
        ids = torch.full((len(rows), width), pad, dtype=torch.long)
        mask = torch.zeros((len(rows), width), dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
            mask[i, : len(r)] = 1
        return {"input_ids": ids, "attention_mask": mask, "pixel_values": to_pixels(tiles)}

    def target_ids(self, texts: list[str]) -> torch.Tensor:
        """Targets (N, 2): the verdict token then ``</s>``; ``ValueError`` for a text that is not a verdict."""
        vocab = self.tokenizer.get_vocab()
        out = []
        for t in texts:
            if t not in vocab or vocab[t] not in self.verdicts.ids:
                raise ValueError(f"target {t!r} is not a bin or <aci>")
            out.append([vocab[t], self.eos_id])
        return torch.tensor(out, dtype=torch.long)

    # --- persistence --------------------------------------------------------------------------------------------
    def save(self, out: Path, extra: dict[str, Any] | None = None) -> None:
        """Write weights (safetensors), config, tokenizer and ``critic.json`` (recipe + extra) to ``out``."""
        from transformers.utils import logging as hf_logging

        out.mkdir(parents=True, exist_ok=True)
        hf_logging.disable_progress_bar()  # one save per epoch: no shard-writing bar inside the training bar
        self.model.save_pretrained(out)
        self.tokenizer.save_pretrained(out)
        meta = {"recipe": self.recipe.to_json(), **(extra or {})}
        (out / "critic.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def to_pixels(tiles: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> normalized float32 (N, 3, H, W)."""
    x = torch.from_numpy(np.ascontiguousarray(tiles)).float().div_(255.0)
    x = (x - torch.from_numpy(IMAGE_MEAN)) / torch.from_numpy(IMAGE_STD)
    return x.permute(0, 3, 1, 2).contiguous()


def florence2_config(recipe: Recipe, tokenizer: PreTrainedTokenizerBase) -> Florence2Config:
    """A Florence-2 config for ``recipe`` whose vocabulary is ``tokenizer``'s."""
    vision = Florence2VisionConfig(**recipe.vision)
    text = BartConfig(vocab_size=len(tokenizer), pad_token_id=tokenizer.pad_token_id,
                      bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                      decoder_start_token_id=tokenizer.eos_token_id, forced_eos_token_id=tokenizer.eos_token_id,
                      scale_embedding=False, **recipe.text)
    return Florence2Config(vision_config=vision, text_config=text, image_token_id=image_token_id(tokenizer),
                           tie_word_embeddings=recipe.tie_embeddings)


def build(recipe: Recipe, seed: int = 0) -> CriticModel:
    """A new Critic for ``recipe``: random weights from its config, or real weights from ``recipe.weights_dir``."""
    if recipe.weights_dir:
        return _from_weights(recipe)
    torch.manual_seed(seed)
    tok = build_tokenizer()
    model = Florence2ForConditionalGeneration(florence2_config(recipe, tok))
    if recipe.text_init_std is not None:
        _init_language(model, recipe.text_init_std)
    return CriticModel(model, tok, recipe)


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


def _from_weights(recipe: Recipe) -> CriticModel:
    """Real Florence-2 weights and tokenizer from a local directory, with the verdict tokens added."""
    path = Path(recipe.weights_dir)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"no Florence-2 config.json in weights_dir {path}")
    model = Florence2ForConditionalGeneration.from_pretrained(path, local_files_only=True)
    tok = add_critic_tokens(AutoTokenizer.from_pretrained(path, local_files_only=True))
    if len(tok) > model.get_input_embeddings().num_embeddings:
        model.resize_token_embeddings(len(tok))
    return CriticModel(model, tok, recipe)


def load(path: Path | str) -> CriticModel:
    """A trained Critic from a checkpoint directory written by ``CriticModel.save``."""
    path = Path(path)
    meta_path = path / "critic.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{path} is not a Critic checkpoint (no critic.json)")
    recipe = Recipe.from_json(json.loads(meta_path.read_text())["recipe"])
    # float32 compute whatever the stored precision (the committed checkpoint is stored in float16)
    model = Florence2ForConditionalGeneration.from_pretrained(path, local_files_only=True, dtype=torch.float32)
    tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    model.eval()
    return CriticModel(model, tok, recipe)


EXPORT_FILES = ("critic.json", "metrics.json", "calibration.json")


def export(src: Path | str, dst: Path | str, dtype: torch.dtype = torch.float16) -> str:
    """Copy a trained checkpoint for shipping: weights in ``dtype``, tokenizer, config, and its JSON records (no
    optimizer state, no frame cache). Returns the weights' SHA-256."""
    import shutil

    src, dst = Path(src), Path(dst)
    critic = load(src)
    dst.mkdir(parents=True, exist_ok=True)
    critic.model.to(dtype).save_pretrained(dst)
    critic.tokenizer.save_pretrained(dst)
    for name in EXPORT_FILES:
        if (src / name).exists():
            shutil.copyfile(src / name, dst / name)
    return checkpoint_sha256(dst)


def trainable_parameters(critic: CriticModel) -> list[torch.nn.Parameter]:
    """The parameters the recipe trains: everything, or everything but the vision tower when it is frozen."""
    vision = critic.model.model.vision_tower
    vision.requires_grad_(not critic.recipe.train.freeze_vision)
    return [p for p in critic.model.parameters() if p.requires_grad]


def file_sha256(path: Path | str) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_sha256(path: Path | str) -> str:
    """SHA-256 of a checkpoint's weights file (``model.safetensors``), the hash a model card reports."""
    weights = Path(path) / "model.safetensors"
    if not weights.exists():
        raise FileNotFoundError(f"no model.safetensors in {path}")
    return file_sha256(weights)
