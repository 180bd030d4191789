"""What every model backend shares: a name, typed options, load + warm-up, and a model card.

A backend's options arrive as strings (``--option key=value``, compose environment). Each backend declares them as
a dataclass (``Backend.Options``, a ``BackendOptions`` subclass with typed, defaulted fields); ``parse_options``
is the one place that checks the names and converts the values, so a misspelled option or a bad value is an
error that names it, never silently ignored.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar


@dataclass(frozen=True)
class Card:
    """The model card a server returns from ``Describe``."""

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


@dataclass(frozen=True)
class BackendOptions:
    """Options every backend takes; a backend subclasses this with its own fields (str, int, float, bool, a
    ``X | None`` of those), each with a default, and checks their ranges in ``__post_init__``."""

    task: str = "arrange_tableware"  # the task vocabulary (trisystem/tasks/<task>.yaml)


_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def _convert(key: str, raw: str, kind: Any) -> Any:
    if isinstance(kind, types.UnionType) or typing.get_origin(kind) is typing.Union:
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        if raw.strip().lower() in ("", "none"):
            return None
        kind = inner[0]
    if kind is bool:
        value = raw.strip().lower()
        if value in _TRUE:
            return True
        if value in _FALSE:
            return False
        raise ValueError(f"option {key}={raw!r}: expected true or false")
    if kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            raise ValueError(f"option {key}={raw!r}: expected {'an integer' if kind is int else 'a number'}") from None
    return raw


def parse_options(cls: type[BackendOptions], raw: Mapping[str, str], backend: str) -> BackendOptions:
    """``cls`` from string options; ``ValueError`` naming an option ``backend`` does not take or a bad value."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ValueError(f"backend {backend!r} has no option(s) {unknown}; it takes {sorted(known)}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _convert(k, v, hints[k]) for k, v in raw.items()})


class BackendUnavailable(RuntimeError):
    """What a backend raises when something it depends on is down or too slow (a remote policy server): the
    client gets UNAVAILABLE, which it retries, not INTERNAL."""


class NoAnswer(RuntimeError):
    """What a learned backend raises when the model supports no allowed answer with enough probability (the
    message names the answer it preferred): the client gets ABORTED, a refusal it may ask again, never a guess."""


class Backend(abc.ABC):
    """A model behind one of the three servers, configured by its typed ``Options``."""

    name: str = ""
    Options: ClassVar[type[BackendOptions]] = BackendOptions

    def __init__(self, options: Mapping[str, str] | None = None) -> None:
        self.options = parse_options(self.Options, options or {}, self.name)

    @abc.abstractmethod
    def load(self) -> None:
        """Load weights or build the model; called once before serving."""

    @abc.abstractmethod
    def warmup(self) -> None:
        """Run the model once on a synthetic input so the first real call is not slow; health waits for it."""

    @abc.abstractmethod
    def card(self) -> Card:
        """Describe what is served."""


def load_backend(registry: dict[str, str], name: str, options: Mapping[str, str] | None = None) -> Any:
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
