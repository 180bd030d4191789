"""The Critic's progress scale: V in [-1, 0] and its B = 101 text bins (paper §3.3).

Bin b in 0..B-1 stands for V = b / (B - 1) - 1, so bin 0 is the start of a subtask (V = -1) and bin 100 its
completion (V = 0). A value maps to the nearest bin. The anomaly token ``<aci>`` shares the output space.
"""

from __future__ import annotations

BINS = 101
ANOMALY_TOKEN = "<aci>"
TAU_SUCC = -0.041  # paper default success threshold on V
N_STAG = 180  # paper default stagnation limit, critic ticks


def bin_to_value(b: int, bins: int = BINS) -> float:
    """The value V of bin ``b``; ``ValueError`` outside 0..bins-1."""
    if not 0 <= b < bins:
        raise ValueError(f"bin {b} outside 0..{bins - 1}")
    return b / (bins - 1) - 1.0


def value_to_bin(v: float, bins: int = BINS) -> int:
    """The nearest bin of value ``v``, clipped to [-1, 0]."""
    v = min(0.0, max(-1.0, float(v)))
    return int(round((v + 1.0) * (bins - 1)))
