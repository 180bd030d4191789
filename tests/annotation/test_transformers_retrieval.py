"""The transformers retrieval backend on a tiny Florence-2 built from a config and saved to a local directory."""

import numpy as np
import pytest
import torch
from transformers import CLIPImageProcessor, Florence2ForConditionalGeneration, Florence2Processor

from annotation.retrieval import TransformersRetrieval
from services.common.learned.florence2 import florence2_config, num_image_tokens
from services.common.learned.tokenizer import IMAGE_TOKEN
from services.critic.learned.model import get_recipe
from services.critic.learned.tokenizer import build_tokenizer
from trisystem import vocabulary
from trisystem.views import CAMERAS, tile_views

PROMPT = "Which subtask is the robot doing?"
TEXTS = [s.text for s in vocabulary.load().subtasks]
VIEW = 32


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(0)
    tok = build_tokenizer(TEXTS + [PROMPT])
    # Florence2Processor reads tokenizer.image_token; a tokenizer saved from the hub carries it in its config,
    # one built offline has to be given it (transformers 5 has no public setter after construction)
    tok._set_model_specific_special_tokens(special_tokens={"image_token": IMAGE_TOKEN})
    cfg = florence2_config(get_recipe("tiny"), tok)
    processor = CLIPImageProcessor(size={"height": VIEW, "width": 3 * VIEW}, do_center_crop=False)
    processor.image_seq_length = num_image_tokens(cfg.vision_config, VIEW, 3 * VIEW)
    out = tmp_path_factory.mktemp("tiny-florence2")
    Florence2ForConditionalGeneration(cfg).save_pretrained(out)
    Florence2Processor(image_processor=processor, tokenizer=tok).save_pretrained(out)
    return out


def _views(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 255, (VIEW, VIEW, 3), dtype=np.uint8) for c in CAMERAS}


def test_scores_are_each_strings_mean_log_likelihood(model_dir):
    backend = TransformersRetrieval(model_dir, prompt=PROMPT)
    views = [_views(0), _views(1)]
    scores = backend.score(views, TEXTS)
    assert scores.shape == (2, len(TEXTS)) and np.isfinite(scores).all() and (scores < 0).all()
    # the same number from the model's own loss on one string
    proc, model = backend.processor, backend.model
    inputs = proc(images=[tile_views(views[1])], text=[PROMPT], return_tensors="pt")
    labels = proc.tokenizer([TEXTS[2]], return_tensors="pt").input_ids
    with torch.inference_mode():
        loss = model(**inputs, labels=labels).loss
    assert scores[1, 2] == pytest.approx(-float(loss), abs=1e-4)
    assert backend.retrieve(views, TEXTS)[0] in TEXTS


def test_a_directory_without_a_model_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        TransformersRetrieval(tmp_path)
