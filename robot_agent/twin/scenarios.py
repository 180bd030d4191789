"""Seeded layout generators for the four scenarios of "arrange the tableware" (paper §4.1).

A ``Layout`` is where each object starts (x, y, yaw on the table) plus, for *Fallen*, when and how the external
push comes. The same (scenario, seed, options) always gives the same layout. Every layout is checked to be
solvable: no two footprints overlap, every object is inside an arm's reach, and for each pick-and-place some arm
reaches both the object and its target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_agent.twin import geometry
from robot_agent.twin.tableware import CUPS, OBJECTS, footprint_radius
from trisystem import vocabulary

SCENARIOS = vocabulary.load().scenarios  # the task file's order: each layout is seeded from its index

X_RANGE = (-0.42, 0.42)
Y_RANGE = (0.24, 0.40)
CLEARANCE = 0.025  # minimum gap between footprints (m)
# Cups in "left_cup" lie beyond the right arm's reach.
LEFT_CUP_X = (-0.46, -0.28)
# The collection restriction of the paper's training data: cups only where the right arm serves them.
RIGHT_CUP_X = (0.14, 0.42)


@dataclass(frozen=True)
class Push:
    """An external push: which cup, when (s of sim time, earliest), horizontal direction (rad), force (N)."""

    cup: str
    time: float
    direction: float
    force: float = 0.46  # on the cup's rim for 0.1 s: 0.4-0.5 N lays it on its side, >= 0.55 N tumbles it over
    duration: float = 0.1


@dataclass(frozen=True)
class Layout:
    """Initial object placements and an optional push."""

    scenario: str
    seed: int
    poses: dict[str, tuple[float, float, float]]  # name -> (x, y, yaw)
    push: Push | None = None


@dataclass(frozen=True)
class LayoutOptions:
    """Options of the generators. ``cups_right_only`` restricts cups to the right arm's side, as the paper's
    training data was (collection); *Left cup* ignores it, staying out of that distribution by design."""

    cups_right_only: bool = False


def _overlaps(poses: dict[str, tuple[float, float, float]], name: str, x: float, y: float) -> bool:
    r = footprint_radius(name)
    for other, (ox, oy, _) in poses.items():
        if math.hypot(x - ox, y - oy) < r + footprint_radius(other) + CLEARANCE:
            return True
    return False


def solvable(poses: dict[str, tuple[float, float, float]]) -> bool:
    """Every pick-and-place of the task has an arm that reaches both the object and its target."""
    xy = {n: np.array(p[:2]) for n, p in poses.items()}
    if not all(geometry.reachable_by_any(xy[n]) for n in OBJECTS):
        return False
    # a bowl is held by its lip, so the gripper works up to a lip radius away from the bowl's (and, when
    # placing, the plate's) centre; the small bowl goes into the large bowl, which by then stands on the plate
    ok_large = any(geometry.reaches(arm, xy["large_bowl"], pad=0.08) and geometry.reaches(arm, xy["plate"], pad=0.05)
                   for arm in geometry.ARMS)
    ok_small = any(geometry.reaches(arm, xy["small_bowl"], pad=0.055) and geometry.reaches(arm, xy["plate"], pad=0.04)
                   for arm in geometry.ARMS)
    ok_cup = any(geometry.reaches(arm, xy["cup_a"], pad=0.03) and geometry.reaches(arm, xy["cup_b"], pad=0.03)
                 for arm in geometry.ARMS)
    return ok_large and ok_small and ok_cup


def _ordered(rng: np.random.Generator, cups_x: tuple[float, float] | None) -> dict[str, tuple[float, float, float]]:
    """Left to right: plate, large bowl, small bowl, cups — a row with jittered gaps."""
    poses: dict[str, tuple[float, float, float]] = {}
    row = ("plate", "large_bowl", "small_bowl", "cup_a", "cup_b")
    widths = [2 * footprint_radius(n) for n in row]
    gaps = rng.uniform(0.028, 0.045, size=len(row) - 1)
    total = sum(widths) + gaps.sum()
    x = -0.5 * total + rng.uniform(-0.02, 0.02)
    y0 = rng.uniform(0.29, 0.34)
    for i, name in enumerate(row):
        cx = x + widths[i] / 2
        poses[name] = (cx, y0 + rng.uniform(-0.02, 0.02), rng.uniform(-math.pi, math.pi))
        x += widths[i] + (gaps[i] if i < len(gaps) else 0.0)
    return poses


def _random_place(rng: np.random.Generator, poses: dict[str, tuple[float, float, float]], name: str,
                  x_range: tuple[float, float], y_range: tuple[float, float] = Y_RANGE) -> bool:
    r = footprint_radius(name)
    for _ in range(200):
        x = rng.uniform(x_range[0] + r, x_range[1] - r) if x_range[1] - x_range[0] > 2 * r else sum(x_range) / 2
        y = rng.uniform(y_range[0], y_range[1])
        if not _overlaps(poses, name, x, y):
            poses[name] = (x, y, rng.uniform(-math.pi, math.pi))
            return True
    return False


def _scattered(rng: np.random.Generator, cups_x: tuple[float, float] | None) -> dict[str, tuple[float, float, float]]:
    """Random placements; with probability 1/2 the small bowl is nearer the plate than the large one."""
    small_nearer = rng.uniform() < 0.5
    for _ in range(500):
        poses: dict[str, tuple[float, float, float]] = {}
        ok = _random_place(rng, poses, "plate", (-0.32, 0.32))
        for name in ("large_bowl", "small_bowl"):
            ok = ok and _random_place(rng, poses, name, X_RANGE)
        for cup in CUPS:
            ok = ok and _random_place(rng, poses, cup, cups_x or X_RANGE)
        if not ok:
            continue
        p = np.array(poses["plate"][:2])
        d_large = np.linalg.norm(np.array(poses["large_bowl"][:2]) - p)
        d_small = np.linalg.norm(np.array(poses["small_bowl"][:2]) - p)
        if (d_small < d_large) == small_nearer and solvable(poses):
            return poses
    raise RuntimeError("no solvable scattered layout found")


def _left_cup(rng: np.random.Generator) -> dict[str, tuple[float, float, float]]:
    """Cups on the far left (only the left arm reaches them); plate and bowls in the middle and right."""
    for _ in range(500):
        poses: dict[str, tuple[float, float, float]] = {}
        ok = True
        for cup in CUPS:
            ok = ok and _random_place(rng, poses, cup, LEFT_CUP_X, (0.22, 0.42))
        ok = ok and _random_place(rng, poses, "plate", (-0.12, 0.30))
        for name in ("large_bowl", "small_bowl"):
            ok = ok and _random_place(rng, poses, name, (-0.2, X_RANGE[1]))
        if ok and solvable(poses) and not any(geometry.reaches("right", np.array(poses[c][:2])) for c in CUPS):
            return poses
    raise RuntimeError("no solvable left_cup layout found")


def _push(rng: np.random.Generator, poses: dict[str, tuple[float, float, float]]) -> Push:
    """Knock one cup away from the robot (+y, within ±25°), at a random moment during the bowl subtasks."""
    cup = CUPS[int(rng.integers(0, 2))]
    return Push(cup=cup, time=float(rng.uniform(2.0, 14.0)),
                direction=float(math.pi / 2 + rng.uniform(-0.44, 0.44)), force=float(rng.uniform(0.42, 0.5)))


def generate(scenario: str, seed: int, options: LayoutOptions = LayoutOptions()) -> Layout:
    """The layout of ``scenario`` for ``seed``; ``ValueError`` for an unknown scenario or a negative seed."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {SCENARIOS}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([SCENARIOS.index(scenario), int(seed)])
    cups_x = RIGHT_CUP_X if options.cups_right_only else None
    for _ in range(100):
        if scenario == "ordered":
            poses = _ordered(rng, cups_x)
        elif scenario == "scattered":
            poses = _scattered(rng, cups_x)
        elif scenario == "left_cup":
            poses = _left_cup(rng)
        else:
            poses = _ordered(rng, cups_x)
        cups_ok = cups_x is None or scenario == "left_cup" or all(
            cups_x[0] <= poses[c][0] <= cups_x[1] for c in CUPS)
        if solvable(poses) and cups_ok:
            push = _push(rng, poses) if scenario == "fallen" else None
            return Layout(scenario=scenario, seed=int(seed), poses=poses, push=push)
    raise RuntimeError(f"no solvable {scenario} layout for seed {seed}")
