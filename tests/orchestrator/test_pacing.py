"""``Pacer``: the Critic loop's rate cap holds the rate on average and catches up a delayed start."""

from __future__ import annotations

import pytest

from orchestrator.pacing import Pacer


def _starts(pacer: Pacer, arrivals: list[float], call_s: float) -> list[float]:
    """Start times of a loop that starts on each arrival once the pacer allows and the previous call is done."""
    starts: list[float] = []
    free_at = 0.0
    for t in arrivals:
        now = max(t, free_at)
        now += pacer.wait_s(now)
        pacer.start(now)
        starts.append(now)
        free_at = now + call_s
    return starts


def test_a_delayed_start_is_caught_up_so_frames_at_the_cap_rate_are_all_judged_in_time() -> None:
    arrivals = [0.05 * i for i in range(100)]
    arrivals[10] += 0.03  # one frame (or the loop) 30 ms late
    lag = [s - a for s, a in zip(_starts(Pacer(20.0), arrivals, call_s=0.025), arrivals, strict=True)]
    assert lag[11] == pytest.approx(0.005)  # the next frame waits only for the late call to end
    assert max(lag[12:]) < 1e-9  # every later one starts the moment it arrives
    spaced = [s - a for s, a in zip(_starts(Pacer(20.0, burst=1), arrivals, call_s=0.025), arrivals, strict=True)]
    assert min(spaced[11:]) == pytest.approx(0.03)  # plain spacing keeps the delay for good


def test_the_rate_holds_on_average_over_a_flood_of_frames() -> None:
    pacer = Pacer(20.0)
    starts = _starts(pacer, [0.001 * i for i in range(2000)], call_s=0.0)
    window = [s for s in starts if s < 2.0]
    assert len(window) <= 20 * 2 + 1  # 20 a second, plus the one burst start
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    assert min(gaps[2:]) == pytest.approx(0.05)  # after the burst, spaced at the period


def test_a_burst_of_one_is_plain_spacing() -> None:
    pacer = Pacer(10.0, burst=1)
    pacer.start(1.0)
    assert pacer.wait_s(1.0) == pytest.approx(0.1)
    assert pacer.wait_s(1.2) == 0.0


def test_bad_rates_are_refused() -> None:
    with pytest.raises(ValueError, match="rate_hz > 0"):
        Pacer(0.0)
    with pytest.raises(ValueError, match="burst >= 1"):
        Pacer(20.0, burst=0)
