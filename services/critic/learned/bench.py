"""Critic benchmark: single-observation latency of the tiny recipe on one thread, for three ways the cameras can enter
Florence-2 — tiled in a row (the chosen layout), tiled in a 2x2 grid (one cell empty), or three separate vision passes
whose image tokens are concatenated (through ``get_image_features`` + ``inputs_embeds``). ``run() -> dict``."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable

import numpy as np
import torch

from services.common.learned.florence2 import num_image_tokens, to_pixels
from services.critic.learned import model as M
from services.critic.learned.decoding import predict
from trisystem.views import CAMERAS, tile_views

SUBTASK = "pick and place the cup"


def _time(fn: Callable[[], object], n: int) -> dict[str, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ms = np.array(ts) * 1000
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "hz": float(1000 / ms.mean())}


def _separate_views(critic: M.CriticModel, views: np.ndarray) -> Callable[[], object]:
    """One vision pass per camera, image tokens concatenated before the prompt, one decoder step."""
    model = critic.model
    prompt = critic.tokenizer(f"Evaluate the progress for task: {SUBTASK}", return_tensors="pt")["input_ids"]
    start = torch.full((1, 1), critic.decoder_start_id)

    @torch.inference_mode()
    def fn() -> object:
        feats = model.get_image_features(to_pixels(views)).pooler_output  # (3, tokens, d)
        embeds = torch.cat([feats.reshape(1, -1, feats.shape[-1]), model.get_input_embeddings()(prompt)], dim=1)
        return model(inputs_embeds=embeds, decoder_input_ids=start).logits

    return fn


def run(n: int = 50) -> dict[str, object]:
    """Latency of each camera layout for the tiny recipe, one thread; prints and returns the figures."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(0)
        frames = {c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in CAMERAS}
        row = M.build(M.TINY)
        results: dict[str, object] = {"recipe": "tiny", "parameters": row.num_parameters(), "threads": 1}
        v = M.TINY.view_size
        results[f"row_{v}x{3 * v}"] = {**_time(lambda: predict(row, row.tile(frames)[None], [SUBTASK]), n),
                                 "image_tokens": row.n_image_tokens}
        grid = M.build(dataclasses.replace(M.TINY, view_size=2 * v, cameras=("cam_high",)))
        views = [tile_views(frames, (c,), v, M.TINY.crops) for c in CAMERAS]
        tile = np.concatenate([np.concatenate(views[:2], 1), np.concatenate([views[2], np.zeros_like(views[2])], 1)])
        results[f"grid_{2 * v}x{2 * v}"] = {**_time(lambda: predict(grid, tile[None], [SUBTASK]), n),
                                   "image_tokens": grid.n_image_tokens}
        stacked = np.stack(views)
        results[f"separate_3x{v}"] = {**_time(_separate_views(row, stacked), n),
                                      "image_tokens": 3 * num_image_tokens(row.model.config.vision_config, v, v)}
    finally:
        torch.set_num_threads(threads)
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    run()
