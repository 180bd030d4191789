"""The learned-model toolkit's training pieces: the random view shift and the weights' moving average in the loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common.learned.tiles import random_shift
from services.common.learned.training import Loop, OptimConfig


def test_random_shift_moves_each_view_on_its_own_and_keeps_shape() -> None:
    rng = np.random.default_rng(0)
    tiles = np.zeros((4, 16, 48, 3), np.uint8)
    tiles[:, 8, 8] = 255  # one bright pixel in the middle of the first view
    tiles[:, 8, 16 + 8] = 255  # and of the second
    out = random_shift(tiles, 16, 2, rng)
    assert out.shape == tiles.shape and out.dtype == np.uint8
    for i in range(4):
        for j in range(2):
            ys, xs = np.nonzero(out[i, :, 16 * j:16 * (j + 1), 0])
            assert len(ys) == 1 and abs(ys[0] - 8) <= 2 and abs(xs[0] - 8) <= 2  # moved within the view, not out
        assert not out[i, :, 32:].any()  # the third view stays black: nothing leaks across views
    moved = {tuple(np.argwhere(out[i, :, :16, 0])[0]) for i in range(4)}
    assert len(moved) > 1  # the samples are shifted differently
    assert random_shift(tiles, 16, 0, rng) is tiles


def _loop(tmp_path, ema: float, epochs: int = 2, resume: bool = False) -> tuple[torch.nn.Linear, list[float]]:
    torch.manual_seed(0)
    net = torch.nn.Linear(1, 1, bias=False)
    saved: list[float] = []
    x = torch.ones(8, 1)

    def batch_loss(rows: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        return ((net(x[rows]) - 3.0) ** 2).mean()

    Loop(out=tmp_path, optim=OptimConfig(lr=0.1, weight_decay=0.0, epochs=epochs, batch_size=1, ema=ema),
         module=net, params=list(net.parameters()), epoch_rows=np.arange(8), batch_loss=batch_loss,
         save=lambda done: saved.append(float(net.weight.detach())), metrics=lambda h: {"epochs": h},
         resume=resume, progress=False).run()
    return net, saved


def test_the_loop_saves_the_averaged_weights_and_trains_on(tmp_path) -> None:
    plain_net, plain = _loop(tmp_path / "plain", ema=0.0)
    net, averaged = _loop(tmp_path / "ema", ema=0.9)
    assert plain_net.weight.item() == pytest.approx(plain[-1])  # without the average, what is saved is what trained
    # the average lags the weights, which walk from their start towards 3
    assert averaged[0] < plain[0] and averaged[-1] < plain[-1]
    assert net.weight.item() == pytest.approx(plain_net.weight.item())  # the average never feeds training


def test_the_average_travels_in_the_train_state_and_is_needed_to_resume(tmp_path) -> None:
    _, saved = _loop(tmp_path / "ema", ema=0.9, epochs=1)
    state = torch.load(tmp_path / "ema" / "train_state.pt", weights_only=False)
    assert state["ema"]["updates"] == 8 and state["ema"]["shadow"][0].item() == pytest.approx(saved[-1])
    _, resumed = _loop(tmp_path / "ema", ema=0.9, epochs=2, resume=True)
    # it went on from the trained weights and the average, towards 3 (a fresh start from 0 would save less)
    assert len(resumed) == 1 and resumed[0] > saved[0]
    _loop(tmp_path / "plain", ema=0.0, epochs=1)
    with pytest.raises(ValueError, match="kept no weight average"):
        _loop(tmp_path / "plain", ema=0.9, epochs=2, resume=True)


def test_a_bad_decay_is_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="ema must be in"):
        _loop(tmp_path, ema=1.0)
