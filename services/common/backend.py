"""What every model backend shares: a name, a config, load + warm-up, and a model card."""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Card:
    """The model card a server returns from ``Describe`` (DESIGN.md §4)."""

    backend: str
    checkpoint_sha256: str = ""
    cameras: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    image_size: int = 224
    state_dim: int = 14
    action_dim: int = 14
    horizon: int = 0
    bins: int = 0
    reads_privileged: bool = False
    task: str = "arrange_tableware"  # the vocabulary the server validates subtasks against
    control_hz: float = 20.0
    extra: dict[str, str] = field(default_factory=dict)


class Backend(abc.ABC):
    """A model behind one of the three servers. ``options`` come from the server's config (strings)."""

    name: str = ""

    def __init__(self, options: dict[str, str] | None = None) -> None:
        self.options = dict(options or {})

    @abc.abstractmethod
    def load(self) -> None:
        """Load weights or build the model; called once before serving."""

    @abc.abstractmethod
    def warmup(self) -> None:
        """Run the model once on a synthetic input so the first real call is not slow; health waits for it."""

    @abc.abstractmethod
    def card(self) -> Card:
        """Describe what is served."""


def load_backend(registry: dict[str, str], name: str, options: dict[str, str] | None = None) -> Any:
    """Instantiate backend ``name`` from a ``{name: "module:Class"}`` registry, importing only that module.

    ``name`` may also be a ``"module:Class"`` path itself, so a backend outside the registry plugs in unchanged.
    """
    if name in registry:
        target = registry[name]
    elif ":" in name:
        target = name
    else:
        raise ValueError(f"unknown backend {name!r}; available: {sorted(registry)} (or give module:Class)")
    module_name, _, cls_name = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), cls_name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"backend {name!r}: cannot import {target}: {e}") from e
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise ValueError(f"backend {name!r}: {target} is not a Backend subclass")
    return cls(options)
