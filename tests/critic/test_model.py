"""The Florence-2 critic: the tiny recipe learns a handful of frames; the base recipe builds and trains one step."""

import numpy as np
import pytest
import torch

from services.critic.learned import model as M
from services.critic.learned.decoding import predict
from services.critic.learned.train import loss_fn
from tests.critic.conftest import synthetic_frames
from trisystem import vocabulary


def _step(critic, opt, inputs, targets):
    dec = torch.cat([torch.full((len(targets), 1), critic.decoder_start_id), targets[:, :1]], dim=1)
    loss = loss_fn(critic, critic.model(**inputs, decoder_input_ids=dec).logits, targets, 0.0)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


def test_tiny_overfits_a_handful_of_frames():
    torch.set_num_threads(1)
    vocab = vocabulary.load()
    critic = M.build(M.get_recipe("tiny", view_size=32), seed=0)
    frames, subtasks, texts = [], [], []
    for g, length in ((0, 30), (1, 24)):
        for k in (0, 11, 23):
            frames.append(critic.tile(synthetic_frames(g, k, length, accident=False)))
            subtasks.append(vocab.subtasks[g].text)
            texts.append(str(round(100 * (k + 1) / length)))
    frames.append(critic.tile(synthetic_frames(1, 15, 24, accident=True)))
    subtasks.append(vocab.subtasks[1].text)
    texts.append("<aci>")
    tiles = np.stack(frames)
    inputs, targets = critic.batch_inputs(tiles, subtasks), critic.target_ids(texts)
    opt = torch.optim.AdamW(critic.model.parameters(), lr=1e-3)
    said: list[str] = []
    for step in range(120):
        critic.model.train()
        _step(critic, opt, inputs, targets)
        if step % 10 == 9:
            critic.model.eval()
            said = [d.verdict.text for d in predict(critic, tiles, subtasks)]
            if said == texts:
                break
    assert said == texts


def test_tiny_is_small():
    critic = M.build(M.TINY)
    assert critic.num_parameters() < 3_000_000  # latency is measured by `critic eval` and the bench, not here
    assert critic.image_shape == (64, 192) and critic.n_image_tokens == 13
    out = predict(critic, np.zeros((1, 64, 192, 3), np.uint8), ["pick and place the cup"])
    assert out[0].verdict.kind in ("progress", "anomaly", "no_verdict")


@pytest.mark.slow  # ≈40-80 s on two shared cores: building and stepping 230 M parameters
def test_base_recipe_builds_from_config_and_trains_one_step():
    torch.set_num_threads(2)
    recipe = M.get_recipe("base", view_size=64)  # real dimensions, small input
    critic = M.build(recipe)
    cfg = critic.model.config
    assert cfg.vision_config.embed_dim == [128, 256, 512, 1024] or tuple(cfg.vision_config.embed_dim) == (
        128, 256, 512, 1024)
    assert cfg.text_config.d_model == 768 and cfg.text_config.encoder_layers == 6
    assert recipe.train.lr == 1e-6 and recipe.train.epochs == 50 and recipe.train.batch_size == 64
    assert recipe.train.freeze_vision and recipe.train.warmup_frac == 0.0 and recipe.train.schedule == "linear"
    params = critic.trainable_parameters()
    assert not any(p.requires_grad for p in critic.model.model.vision_tower.parameters())
    assert any(p is critic.model.model.multi_modal_projector.image_projection.weight for p in params)
    opt = torch.optim.AdamW(params, lr=recipe.train.lr)
    tiles = np.random.default_rng(0).integers(0, 255, (2, 64, 192, 3), dtype=np.uint8)
    inputs = critic.batch_inputs(tiles, ["pick and place the cup", "right the fallen cup"])
    vision_before = next(critic.model.model.vision_tower.parameters()).clone()
    loss = _step(critic, opt, inputs, critic.target_ids(["50", "<aci>"]))
    assert np.isfinite(loss)
    assert torch.equal(next(critic.model.model.vision_tower.parameters()), vision_before)


def test_bad_inputs_are_named():
    critic = M.build(M.get_recipe("tiny", view_size=32))
    with pytest.raises(ValueError, match="lack camera"):
        critic.tile({"cam_high": np.zeros((32, 32, 3), np.uint8)})
    with pytest.raises(ValueError, match="uint8"):
        critic.tile({c: np.zeros((32, 32, 3), np.float32) for c in critic.recipe.cameras})
    with pytest.raises(ValueError, match="not a bin"):
        critic.target_ids(["hello"])
    with pytest.raises(ValueError, match="unknown recipe"):
        M.get_recipe("huge")
