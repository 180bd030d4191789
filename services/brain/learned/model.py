"""The Brain model: the toolkit's Florence-2 (``services.common.learned.florence2``) on the tiled cameras, asked
the paper's prompt "Task: l; Info: m; Current Subtask:" (m "None" when there is no memory) and answering the
subtask's text, then ``</s>``. The answers it may give are the task's subtasks in one phrasing (plain, or
arm-explicit for the Table-2 ablation) and the terminal string; the tokenizer is trained offline on the prompts
and those answers."""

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
from services.common.learned.tokenizer import add_image_token, train_bpe
from services.common.learned.training import OptimConfig
from trisystem import vocabulary
from trisystem.views import TABLE_CROPS

META_FILE = "brain.json"
PROMPT = "Task: {instruction}; Info: {memory}; Current Subtask:"  # paper §3.2
NO_MEMORY = "None"


def prompt(instruction: str, memory: str) -> str:
    """The Brain's prompt for instruction l and memory m ("" is None)."""
    return PROMPT.format(instruction=instruction, memory=memory or NO_MEMORY)


def answers(arm_explicit: bool, task: str = "arrange_tableware") -> list[str]:
    """What the Brain may answer: the task's subtasks in the chosen phrasing, then the terminal string."""
    v = vocabulary.load(task)
    subtasks = v.arm_explicit if arm_explicit else v.subtasks
    return [s.text for s in subtasks] + [v.terminal]


def memories(arm_explicit: bool, task: str = "arrange_tableware") -> list[str]:
    """Every memory m the runtime may send, "" (None) first."""
    v = vocabulary.load(task)
    subtasks = v.arm_explicit if arm_explicit else v.subtasks
    return ["", *(v.completed(s.text) for s in subtasks), v.memory_accident, v.memory_stagnation]


@dataclass(frozen=True)
class BrainTrainConfig(OptimConfig):
    """The toolkit's optimizer and schedule, and what the samples are made of."""

    epochs: int = 4
    batch_size: int = 32
    source: str = "auto"  # subtask labels: "auto" (the annotation pipeline, the paper's) or "gt" (twin truth)
    arm_explicit: bool = False  # answers (and memories) in the arm-explicit phrasing
    window: int = 4  # frames on each side of a decision moment that are samples too
    stagnation_per_segment: int = 4  # "stagnation timeout" samples drawn inside each segment
    alarms_per_segment: int = 2  # "accident happened" samples inside a segment without one (a false <aci>)
    lead_stride: int = 2  # every n-th frame from the twin's end of an accident to the labels' switch (0: none)
    park_stride: int = 4  # every n-th frame of parked arms (``twin collect --park``) is a stagnation sample (0: none)
    # Moments that only the image decides (a cup down after a completion, what is left after righting it) are a
    # few % of the samples: each (kind, target) group is repeated towards the median group's size, at most this
    # many times per epoch (1: as recorded).
    rare_boost: int = 8
    augment: bool = True


@dataclass(frozen=True, kw_only=True)
class Recipe(ModelRecipe):
    """A Brain model: the toolkit's views and sizes, and the Brain's training defaults."""

    train: BrainTrainConfig = field(default_factory=BrainTrainConfig)

    @staticmethod
    def from_json(raw: dict[str, Any]) -> Recipe:
        fields = ModelRecipe.fields_from_json(raw)
        fields["train"] = BrainTrainConfig(**fields.get("train", {}))
        return Recipe(**fields)


TINY = Recipe(
    name="tiny",
    view_size=64,
    vision=dict(depths=(1, 1, 1, 1), embed_dim=(32, 64, 96, 128), num_heads=(1, 2, 3, 4), num_groups=(1, 2, 3, 4),
                window_size=6, drop_path_rate=0.0, projection_dim=128),
    text=dict(d_model=128, encoder_layers=2, decoder_layers=2, encoder_attention_heads=4, decoder_attention_heads=4,
              encoder_ffn_dim=256, decoder_ffn_dim=256, max_position_embeddings=128, dropout=0.0,
              attention_dropout=0.0, activation_dropout=0.0),
    crops=dict(TABLE_CROPS),
    tie_embeddings=False,
    text_init_std=0.08,
)
RECIPES: dict[str, Recipe] = {"tiny": TINY}


def get_recipe(name: str, **overrides: Any) -> Recipe:
    """A recipe by name with top-level fields replaced."""
    if name not in RECIPES:
        raise ValueError(f"unknown Brain recipe {name!r}; available: {sorted(RECIPES)}")
    return dataclasses.replace(RECIPES[name], **overrides)


class BrainModel:
    """A Florence-2 model, its tokenizer and recipe, and the Brain's prompt and answer formatting."""

    def __init__(self, model: Florence2ForConditionalGeneration, tokenizer: PreTrainedTokenizerBase,
                 recipe: Recipe) -> None:
        self.model = model
        self.tokenizer = tokenizer
        self.recipe = recipe
        self.inputs = EncoderInputs(model, tokenizer, recipe)
        self.answers = answers(recipe.train.arm_explicit)
        self.answer_ids = [self.answer_token_ids(a) for a in self.answers]

    @property
    def decoder_start_id(self) -> int:
        return int(self.model.config.text_config.decoder_start_token_id)

    def answer_token_ids(self, text: str) -> list[int]:
        """The decoder target of an answer: its tokens, then ``</s>``."""
        return self.tokenizer(text, add_special_tokens=False)["input_ids"] + [int(self.tokenizer.eos_token_id)]

    def batch_inputs(self, tiles: np.ndarray, instructions: list[str], memories: list[str]
                     ) -> dict[str, torch.Tensor]:
        return self.inputs.batch(tiles, [prompt(i, m) for i, m in zip(instructions, memories, strict=True)])

    def num_parameters(self) -> int:
        return florence2.num_parameters(self.model)

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return florence2.trainable_parameters(self.model, self.recipe.train.freeze_vision)

    def save(self, out: Path, extra: dict[str, Any] | None = None) -> None:
        checkpoint.save(out, self.model, self.tokenizer, META_FILE, {"recipe": self.recipe.to_json(), **(extra or {})})


def build(recipe: Recipe, seed: int = 0) -> BrainModel:
    """A new Brain: random weights from the recipe's configs, or real weights from ``recipe.weights_dir``."""
    if recipe.weights_dir:
        model, tok = florence2.load_weights_dir(recipe.weights_dir)
        add_image_token(tok)
        florence2.fit_embeddings(model, tok)
        return BrainModel(model, tok, recipe)
    corpus = [prompt(vocabulary.load().instruction, m) for m in memories(recipe.train.arm_explicit)]
    tok = train_bpe(corpus + answers(recipe.train.arm_explicit))
    add_image_token(tok)
    return BrainModel(florence2.build_model(recipe, tok, seed), tok, recipe)


def load(path: Path | str) -> BrainModel:
    """A trained Brain from a checkpoint directory written by ``BrainModel.save``."""
    recipe = Recipe.from_json(checkpoint.read_meta(path, META_FILE, "Brain")["recipe"])
    model, tok = florence2.load_trained(path)
    return BrainModel(model, tok, recipe)
