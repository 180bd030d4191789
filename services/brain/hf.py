"""The ``hf`` Brain backend: any transformers image-text-to-text model from a local directory
(``AutoProcessor`` + ``AutoModelForImageTextToText``, no ``trust_remote_code``), asked through its chat template
(or, for a processor that has none, with the plain prompt: such a processor places the image tokens itself).

The cameras go as several images (one per camera) or as one image of the views tiled side by side; the prompt is
a template over the instruction and the memory (the paper's by default). The model's free text is mapped onto the
task's vocabulary by one rule, in order:

1. normalized (lower case, punctuation dropped, spaces collapsed), it equals a subtask string (either phrasing) or
   the terminal string: that one;
2. else it contains one or more of them: the longest (so "... with the left arm" wins over its plain phrasing);
3. else it is ``no_plan`` (ABORTED, with the text), never a guess.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.brain.backend import BrainBackend
from services.common.backend import BackendOptions, Card, NoAnswer
from services.common.learned.checkpoint import file_sha256
from trisystem import vocabulary
from trisystem.observation import RobotObservation
from trisystem.views import CAMERAS, tile_views

PAPER_PROMPT = "Task: {instruction}; Info: {memory}; Current Subtask:"
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass(frozen=True)
class HFBrainOptions(BackendOptions):
    model_dir: str = ""  # a local directory holding the model and its processor (config, weights, tokenizer)
    prompt: str = PAPER_PROMPT  # ``{instruction}`` and ``{memory}`` are filled in; memory "" is "None"
    cameras: str = ",".join(CAMERAS)
    images: str = "separate"  # "separate": one image per camera; "tiled": one image, the views side by side
    view_size: int = 224  # each camera's side before it goes to the processor
    dtype: str = "float32"
    max_new_tokens: int = 24
    threads: int = 1
    image_size: int = 224  # the camera frames the robot sends

    def __post_init__(self) -> None:
        if not self.model_dir:
            raise ValueError("option model_dir is required: a local directory with the model and its processor")
        if self.images not in ("separate", "tiled"):
            raise ValueError(f"option images={self.images!r}: 'separate' or 'tiled'")
        if self.dtype not in DTYPES:
            raise ValueError(f"option dtype={self.dtype!r}: one of {sorted(DTYPES)}")
        if "{instruction}" not in self.prompt:
            raise ValueError("option prompt must contain {instruction}")
        unknown = [c for c in self.camera_list if c not in CAMERAS]
        if unknown or not self.camera_list:
            raise ValueError(f"option cameras={self.cameras!r}: choose from {list(CAMERAS)}")
        if self.max_new_tokens < 1 or self.threads < 1 or self.view_size < 1:
            raise ValueError("options max_new_tokens, threads and view_size must be >= 1")

    @property
    def camera_list(self) -> tuple[str, ...]:
        return tuple(c.strip() for c in self.cameras.split(",") if c.strip())


def _normal(text: str) -> str:
    return " ".join(re.sub(r"[^a-z0-9 ]+", " ", text.lower()).split())


def map_answer(text: str, allowed: Sequence[str]) -> str | None:
    """The vocabulary string a free-text answer stands for (the module's rule), or None."""
    t = _normal(text)
    by_norm = {_normal(a): a for a in allowed}
    if t in by_norm:
        return by_norm[t]
    inside = [a for n, a in by_norm.items() if n and n in t]
    return max(inside, key=len) if inside else None


class HFBrain(BrainBackend):
    """g_t from a local transformers VLM; reads the cameras only."""

    name = "hf"
    Options = HFBrainOptions
    options: HFBrainOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        super().__init__(options)
        self.vocab = vocabulary.load(self.options.task)
        self.allowed = list(self.vocab.all_texts)
        self.processor = None
        self.model = None
        self.sha256 = ""

    def load(self) -> None:
        from transformers import AutoModelForImageTextToText, AutoProcessor

        path = Path(self.options.model_dir)
        if not (path / "config.json").exists():
            raise FileNotFoundError(f"no config.json in model_dir {path}")
        torch.set_num_threads(self.options.threads)
        self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
        self.model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True,
                                                                 dtype=DTYPES[self.options.dtype]).eval()
        weights = sorted(path.glob("*.safetensors"))
        self.sha256 = file_sha256(weights[0]) if len(weights) == 1 else ""

    def warmup(self) -> None:
        size = self.options.image_size
        obs = RobotObservation(images={c: np.zeros((size, size, 3), np.uint8) for c in CAMERAS},
                               state=np.zeros(14, np.float32))
        self.answer(obs, self.vocab.instruction, "")

    def card(self) -> Card:
        o = self.options
        return Card(backend=self.name, checkpoint_sha256=self.sha256, cameras=o.camera_list, image_size=o.image_size,
                    task=self.vocab.task,
                    extra={"model_dir": o.model_dir, "model": type(self.model).__name__, "images": o.images,
                           "dtype": o.dtype, "prompt": o.prompt})

    def answer(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        """The model's free text for this observation and prompt."""
        from PIL import Image

        assert self.processor is not None and self.model is not None, "load() first"
        o = self.options
        cams = o.camera_list
        if o.images == "tiled":
            images = [Image.fromarray(tile_views(obs.images, cams, o.view_size))]
        else:
            images = [Image.fromarray(tile_views(obs.images, (c,), o.view_size)) for c in cams]
        text = o.prompt.format(instruction=instruction, memory=memory or "None")
        if getattr(self.processor, "chat_template", None):
            content = [*({"type": "image"} for _ in images), {"type": "text", "text": text}]
            prompt = self.processor.apply_chat_template([{"role": "user", "content": content}],
                                                        add_generation_prompt=True)
        else:  # a processor without a chat template places the image tokens itself
            prompt = text
        inputs = self.processor(text=[prompt], images=images, return_tensors="pt")
        with torch.inference_mode():
            out = self.model.generate(**inputs, max_new_tokens=o.max_new_tokens, do_sample=False)
        return self.processor.batch_decode(out[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)[0]

    def plan(self, obs: RobotObservation, instruction: str, memory: str) -> str:
        text = self.answer(obs, instruction, memory)
        mapped = map_answer(text, self.allowed)
        if mapped is None:
            raise NoAnswer(f"no_plan: the model answered {text[:200]!r}, which names no {self.vocab.task} subtask")
        return mapped
