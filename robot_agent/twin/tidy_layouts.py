"""Seeded layouts of "tidy up the desk": where the bag lies and in what shape, where the bottles and the tissue are.

The bag lies in the middle of the desk with its mouth toward the robot; the bottles stand on either side of it
(one left, one right) and the tissue lies in front, to one side; both stay ``CLEARANCE`` clear of the flat bag's
footprint (lip included), so nothing starts under or on the bag. The bag's shape is the scenario's: ``flat``,
``crumpled`` (pushed together with random wrinkles) or ``folded`` (its sealed end folded over the mouth, the flap
reaching past the lip onto the desk, meant to let the flap's edge be picked up alone: not yet tried). The same
(scenario, seed) always gives the same layout; every object is inside an arm's reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_agent.twin import geometry
from robot_agent.twin.tidy_desk import BOTTLES, BagConfig, BagMesh, BottleShape, TissueConfig
from trisystem import vocabulary

SCENARIOS = vocabulary.load("tidy_desk").scenarios  # the task file's order: each layout is seeded from its index
BAG_CENTRE = (0.0, 0.34)  # m, jittered per seed
CLEARANCE = 0.02  # m between the flat bag's footprint and a bottle or the tissue
BOTTLE_RADIUS = BottleShape().radius
TISSUE_RADIUS = TissueConfig().radius * (1 + TissueConfig().jitter)
FOLD_AT = 0.6  # the sealed end's share of the length that a fold lays over the rest (past half: it overhangs)


@dataclass(frozen=True)
class TidyLayout:
    """Initial placements: the bag's centre and heading (its mouth's outward direction, rad), its shape, and
    (x, y, yaw) of the bottles and (x, y) of the tissue."""

    scenario: str
    seed: int
    bag: tuple[float, float, float]
    bottles: dict[str, tuple[float, float, float]]
    tissue: tuple[float, float]
    wrinkle_seed: int = 0


def _clear_of_bag(xy: tuple[float, float], bag: tuple[float, float, float], c: BagConfig, margin: float) -> bool:
    """Whether ``xy`` lies at least ``margin`` outside the flat bag's footprint (lip included)."""
    x, y, heading = bag
    yaw = heading - math.pi / 2
    dx, dy = xy[0] - x, xy[1] - y
    u = math.cos(yaw) * dx + math.sin(yaw) * dy  # across the bag
    v = -math.sin(yaw) * dx + math.cos(yaw) * dy  # along it, toward the mouth
    inside_u = abs(u) < c.width / 2 + margin
    inside_v = -c.length / 2 - margin < v < c.length / 2 + c.lip + margin
    return not (inside_u and inside_v)


def generate(scenario: str, seed: int, bag_config: BagConfig | None = None) -> TidyLayout:
    """The layout of ``scenario`` for ``seed`` (objects kept clear of a bag of ``bag_config``, default the default
    bag); ``ValueError`` for an unknown scenario or a negative seed."""
    bag_config = bag_config or BagConfig()
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {SCENARIOS}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([100 + SCENARIOS.index(scenario), int(seed)])
    bx = BAG_CENTRE[0] + rng.uniform(-0.03, 0.03)
    by = BAG_CENTRE[1] + rng.uniform(-0.02, 0.02)
    heading = -math.pi / 2 + rng.uniform(-0.25, 0.25)  # mouth toward the robot (-y), give or take 15°
    bag = (bx, by, heading)
    bottles: dict[str, tuple[float, float, float]] = {}
    for name, side in zip(BOTTLES, (-1.0, 1.0), strict=True):
        while name not in bottles:
            xy = (side * rng.uniform(0.2, 0.32), rng.uniform(0.26, 0.40))
            if _clear_of_bag(xy, bag, bag_config, CLEARANCE + BOTTLE_RADIUS):
                bottles[name] = (*xy, rng.uniform(-math.pi, math.pi))
    tissue = None
    while tissue is None:
        xy = (float(rng.choice([-1.0, 1.0])) * rng.uniform(0.12, 0.22), rng.uniform(0.15, 0.2))
        if _clear_of_bag(xy, bag, bag_config, CLEARANCE + TISSUE_RADIUS):
            tissue = xy
    for xy in (*[b[:2] for b in bottles.values()], tissue, (bx, by)):
        if not geometry.reachable_by_any(np.array(xy)):
            raise RuntimeError(f"{scenario} layout {seed} puts an object out of reach at {xy}")
    return TidyLayout(scenario=scenario, seed=int(seed), bag=bag, bottles=bottles, tissue=tissue,
                      wrinkle_seed=int(rng.integers(0, 2**31 - 1)))


def bag_vertices(layout: TidyLayout, c: BagConfig, mesh: BagMesh) -> np.ndarray:
    """World positions of the bag's vertices for ``layout`` (before settling)."""
    p = mesh.points.copy()
    p[:, 1] -= c.length / 2  # bag frame centred on the bag; +y toward the mouth
    rng = np.random.default_rng(layout.wrinkle_seed)
    if layout.scenario == "crumpled":
        # pushed together to 3/4 of its size, with wrinkles a few centimetres high
        p[:, :2] *= 0.75
        phase = rng.uniform(0, 2 * math.pi, size=2)
        p[:, 2] += 0.012 * (1 + np.sin(p[:, 0] / 0.035 + phase[0]) * np.cos(p[:, 1] / 0.045 + phase[1]))
        p[:, :2] += rng.normal(0.0, 0.006, size=(len(p), 2))
    elif layout.scenario == "folded":
        # the sealed end flipped over a crease across the bag (FOLD_AT lies on a mesh row): y -> 2 y_f - y, the
        # flap's layers upside down on the bag's (and its lip's) top face, the crease rows rounded between them
        yf = FOLD_AT * c.length - c.length / 2
        flap = p[:, 1] < yf - 1e-9
        crease = np.abs(p[:, 1] - yf) < 1e-9
        stack = 4 * c.radius + c.gap  # the flap's lower face on the bag's upper face
        p[flap, 1] = 2 * yf - p[flap, 1]
        on_bag = p[:, 1] <= c.length / 2 + c.lip
        p[flap, 2] = np.where(on_bag[flap], stack, 0.0) + (c.gap - p[flap, 2])
        p[crease, 1] -= 0.5 * stack - p[crease, 2]  # the outer (bottom) layer bulges out furthest
        p[crease, 2] += 0.5 * stack
    p[:, 2] += c.radius + 0.0005
    x, y, heading = layout.bag
    yaw = heading - math.pi / 2  # the bag frame's +y is the mouth's direction
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    out = p.copy()
    out[:, :2] = p[:, :2] @ rot.T + np.array([x, y])
    return out
