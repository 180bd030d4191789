"""The trained policy as one thing: the network, its normalizer and prompt table, saved to and loaded from a
checkpoint directory (``model.safetensors``, ``flow.json``), and its batched prediction."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from services.cerebellum.flow.config import FlowConfig
from services.cerebellum.flow.model import FlowPolicy
from services.cerebellum.flow.processor import Normalizer, TextTable, relative_mask
from services.common.learned.checkpoint import WEIGHTS_FILE, read_meta

META_FILE = "flow.json"
TEXTS_KEY = "prompt_table"


class Policy:
    """A flow policy with everything it needs to turn observations into joint targets."""

    def __init__(self, config: FlowConfig, net: FlowPolicy, normalizer: Normalizer, texts: TextTable) -> None:
        self.config = config
        self.net = net
        self.normalizer = normalizer
        self.texts = texts

    def predict(self, tiles: np.ndarray, states: np.ndarray, prompts: Sequence[str], noise: torch.Tensor,
                steps: int | None = None) -> np.ndarray:
        """Absolute (N, H, A) joint-target chunks for tiled views (N, V, n*V, 3), states (N, S), prompts, and the
        initial noise (N, H * A) of the sampler, integrated in ``steps`` Euler steps (default the config's)."""
        self.net.eval()
        with torch.inference_mode():
            cond = self.net.condition(self.net.features(torch.from_numpy(np.ascontiguousarray(tiles))),
                                      torch.from_numpy(self.normalizer.state(states)), self.texts(prompts))
            out = self.net.sample(cond, noise, steps).numpy()
        return self.normalizer.actions(out, states.astype(np.float32))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def save(self, out: Path, extra: dict[str, Any] | None = None, dtype: torch.dtype = torch.float32) -> None:
        """Write ``model.safetensors`` (the network in ``dtype`` and the prompt table) and ``flow.json``."""
        out.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().to(dtype).contiguous() for k, v in self.net.state_dict().items()}
        tensors[TEXTS_KEY] = self.texts.tensor().contiguous()
        save_file(tensors, str(out / WEIGHTS_FILE))
        meta = {"config": self.config.to_json(), "normalizer": self.normalizer.to_json(),
                "prompts": self.texts.texts, **(extra or {})}
        (out / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def load(path: Path | str) -> Policy:
    """A trained policy from a checkpoint directory, in float32 whatever the stored precision."""
    meta = read_meta(path, META_FILE, "flow Cerebellum")
    config = FlowConfig.from_json(meta["config"])
    tensors = load_file(str(Path(path) / WEIGHTS_FILE))
    table = tensors.pop(TEXTS_KEY).float()
    net = FlowPolicy(config)
    net.load_state_dict({k: v.float() for k, v in tensors.items()})
    net.eval()
    norm = Normalizer.from_json(meta["normalizer"], relative_mask(config.action_dim, config.relative_arms))
    return Policy(config, net, norm, TextTable(meta["prompts"], table))
