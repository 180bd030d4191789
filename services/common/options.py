"""Typed access to a backend's string options (``--option key=value``), with errors that name the option."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def check_known(options: Mapping[str, str], known: Iterable[str], backend: str) -> None:
    """``ValueError`` naming any option ``backend`` does not take."""
    allowed = set(known)
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"backend {backend!r} has no option(s) {unknown}; it takes {sorted(allowed)}")


def get_bool(options: Mapping[str, str], key: str, default: bool) -> bool:
    """Option ``key`` as a bool (true/false, yes/no, on/off, 1/0)."""
    raw = options.get(key)
    if raw is None:
        return default
    value = raw.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ValueError(f"option {key}={raw!r}: expected true or false")


def get_int(options: Mapping[str, str], key: str, default: int, *, minimum: int | None = None) -> int:
    """Option ``key`` as an int, at least ``minimum`` if given."""
    raw = options.get(key)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"option {key}={raw!r}: expected an integer") from None
    if minimum is not None and value < minimum:
        raise ValueError(f"option {key}={value}: must be at least {minimum}")
    return value
