"""The ``hf`` Brain backend end to end on a real architecture: a LLaVA (CLIP vision tower, Llama language model)
with tiny widths, built from its configs, taught for a few steps to answer a subtask, saved with its processor to a
local directory, then loaded by the backend, prompted, and its answer mapped onto the vocabulary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    CLIPImageProcessor,
    CLIPVisionConfig,
    LlamaConfig,
    LlavaConfig,
    LlavaForConditionalGeneration,
    LlavaProcessor,
    PreTrainedTokenizerFast,
)

from services.brain.backend import BACKENDS
from services.brain.hf import PAPER_PROMPT, map_answer
from services.common.backend import NoAnswer, load_backend
from trisystem import vocabulary
from trisystem.observation import RobotObservation
from trisystem.views import CAMERAS

VOCAB = vocabulary.load()
ANSWER = VOCAB.subtasks[1].text
TEMPLATE = ("{% for m in messages %}{{ m['role'] }}: {% for c in m['content'] %}{% if c['type'] == 'image' %}<image>"
            "{% else %}{{ c['text'] }}{% endif %}{% endfor %}\n{% endfor %}{% if add_generation_prompt %}assistant:"
            "{% endif %}")


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    corpus = list(VOCAB.all_texts) + [PAPER_PROMPT.format(instruction=VOCAB.instruction, memory="None")]
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    bpe.train_from_iterator(corpus * 4, trainers.BpeTrainer(vocab_size=400, special_tokens=["<pad>", "<s>", "</s>",
                                                                                            "<image>"],
                                                              initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                                              show_progress=False))
    tok = PreTrainedTokenizerFast(tokenizer_object=bpe, bos_token="<s>", eos_token="</s>", pad_token="<pad>",
                                  extra_special_tokens={"image_token": "<image>"})
    image_processor = CLIPImageProcessor(size={"height": 56, "width": 56}, crop_size={"height": 56, "width": 56},
                                         do_center_crop=False)
    processor = LlavaProcessor(image_processor=image_processor, tokenizer=tok, patch_size=14,
                               vision_feature_select_strategy="default", chat_template=TEMPLATE,
                               num_additional_image_tokens=1)
    config = LlavaConfig(
        vision_config=CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                       num_attention_heads=2, image_size=56, patch_size=14),
        text_config=LlamaConfig(vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=512,
                                pad_token_id=tok.pad_token_id, bos_token_id=tok.bos_token_id,
                                eos_token_id=tok.eos_token_id),
        image_token_id=tok.convert_tokens_to_ids("<image>"), vision_feature_select_strategy="default",
        vision_feature_layer=-1)
    model = LlavaForConditionalGeneration(config)
    # teach it one answer for the start prompt, so that mapping a real answer is what the test sees
    images = [Image.fromarray(np.zeros((56, 56, 3), np.uint8))] * len(CAMERAS)
    text = PAPER_PROMPT.format(instruction=VOCAB.instruction, memory="None")
    msgs = [{"role": "user", "content": [*({"type": "image"} for _ in images), {"type": "text", "text": text}]}]
    prompt = processor.apply_chat_template(msgs, add_generation_prompt=True)
    inputs = processor(text=[prompt + " " + ANSWER + "</s>"], images=images, return_tensors="pt")
    n_prompt = processor(text=[prompt], images=images, return_tensors="pt")["input_ids"].shape[1]
    labels = inputs["input_ids"].clone()
    labels[:, :n_prompt] = -100
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(60):
        loss = model(**inputs, labels=labels).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = tmp_path_factory.mktemp("tiny-llava")
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def test_load_prompt_answer_and_map(model_dir: Path) -> None:
    backend = load_backend(BACKENDS, "hf", {"model_dir": str(model_dir), "view_size": "56", "max_new_tokens": "12"})
    backend.load()
    card = backend.card()
    assert card.backend == "hf" and card.extra["model"] == "LlavaForConditionalGeneration" and not card.reads_privileged
    obs = RobotObservation(images={c: np.zeros((224, 224, 3), np.uint8) for c in CAMERAS},
                           state=np.zeros(14, np.float32))
    assert ANSWER in backend.answer(obs, VOCAB.instruction, "")
    assert backend.plan(obs, VOCAB.instruction, "") == ANSWER
    tiled = load_backend(BACKENDS, "hf", {"model_dir": str(model_dir), "images": "tiled", "view_size": "56"})
    tiled.load()
    assert isinstance(tiled.answer(obs, VOCAB.instruction, VOCAB.memory_accident), str)  # one image of three views


def test_an_answer_outside_the_vocabulary_is_no_plan(model_dir: Path) -> None:
    backend = load_backend(BACKENDS, "hf", {"model_dir": str(model_dir), "view_size": "56", "max_new_tokens": "1"})
    backend.load()
    obs = RobotObservation(images={c: np.zeros((224, 224, 3), np.uint8) for c in CAMERAS},
                           state=np.zeros(14, np.float32))
    with pytest.raises(NoAnswer, match="no_plan: the model answered"):  # one token cannot name a subtask
        backend.plan(obs, VOCAB.instruction, "")


def test_the_mapping_rule() -> None:
    allowed = list(VOCAB.all_texts)
    plain, explicit = VOCAB.subtasks[2].text, VOCAB.arm_explicit[4].text
    assert map_answer(f"  {plain.upper()}. ", allowed) == plain
    assert map_answer(f"I would now {explicit}, then stop", allowed) == explicit  # the longest one inside
    assert map_answer("wipe the table", allowed) is None
    with pytest.raises(ValueError, match="model_dir is required"):
        load_backend(BACKENDS, "hf", {})
