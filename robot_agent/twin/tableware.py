"""The tableware of "arrange the tableware": a plate, two bowls and two cups built from primitive geoms.

Bowls and cups are tapered shells (a bottom disc plus a ring of tilted wall plates) so that the small bowl fits in
the large one and one cup nests in the other. Bowls carry a short vertical lip at the top of the wall: the
gripper pinches it (one finger inside, one outside), which is how a parallel gripper picks a bowl wider than its
stroke. Cups (5.6 cm across at the rim, the gripper opens to ~7 cm) are grasped whole. Every body has an explicit
inertial because the arm assets set ``inertiagrouprange`` (geom-derived inertia would ignore our geoms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

OBJECTS = ("plate", "large_bowl", "small_bowl", "cup_a", "cup_b")
CUPS = ("cup_a", "cup_b")

# Contact settings that held grasps by friction (measured when the twin was built): condim 4 (torsional
# friction), friction 1.
_FRICTION = (1.0, 0.02, 0.0001)
# Stiff contacts (like the fingers'): soft ones let a held cup creep through the fingers
_SOLREF = (0.005, 1.0)
_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
_SEGMENTS = 16


@dataclass(frozen=True)
class Shell:
    """A tapered shell: bottom outer radius, rim outer radius, height, wall thickness, lip height, mass."""

    bottom_radius: float
    top_radius: float
    height: float
    wall: float
    lip: float
    mass: float
    rgba: tuple[float, float, float, float]

    @property
    def slope(self) -> float:
        """Radius gained per metre of height along the tapered part."""
        return (self.top_radius - self.bottom_radius) / (self.height - self.lip)

    def outer_radius(self, z: float) -> float:
        """Outer radius at height ``z`` above the shell's bottom."""
        z = min(max(z, 0.0), self.height - self.lip)
        return self.bottom_radius + self.slope * z


@dataclass(frozen=True)
class Plate:
    radius: float
    thickness: float
    mass: float
    rgba: tuple[float, float, float, float]


PLATE = Plate(radius=0.095, thickness=0.012, mass=0.25, rgba=(0.92, 0.92, 0.88, 1.0))
LARGE_BOWL = Shell(bottom_radius=0.052, top_radius=0.078, height=0.062, wall=0.006, lip=0.022, mass=0.12,
                   rgba=(0.20, 0.45, 0.80, 1.0))
SMALL_BOWL = Shell(bottom_radius=0.034, top_radius=0.054, height=0.048, wall=0.005, lip=0.02, mass=0.08,
                   rgba=(0.85, 0.55, 0.15, 1.0))
CUP = Shell(bottom_radius=0.018, top_radius=0.028, height=0.08, wall=0.004, lip=0.0, mass=0.06,
            rgba=(0.80, 0.20, 0.25, 1.0))
CUP_B_RGBA = (0.25, 0.65, 0.30, 1.0)

SHAPES: dict[str, Shell | Plate] = {"plate": PLATE, "large_bowl": LARGE_BOWL, "small_bowl": SMALL_BOWL,
                                     "cup_a": CUP, "cup_b": CUP}


def footprint_radius(name: str) -> float:
    """Largest horizontal radius of an upright object (for layout spacing)."""
    s = SHAPES[name]
    return s.radius if isinstance(s, Plate) else s.top_radius


def height(name: str) -> float:
    s = SHAPES[name]
    return s.thickness if isinstance(s, Plate) else s.height


def nest_offset(inner: Shell, outer: Shell) -> float:
    """Height of ``inner``'s bottom above ``outer``'s bottom once it rests inside ``outer``.

    The lowest height at which ``inner`` clears ``outer``'s inner wall everywhere below the rim: either it sits on
    the floor, or its tapered wall wedges against the outer wall. Used by success checks and place heights.
    """
    hs = np.linspace(0.0, inner.height, 41)
    for z in np.arange(outer.wall, outer.height, 0.0005):
        inside = z + hs <= outer.height
        room = np.array([outer.outer_radius(z + h) - outer.wall for h in hs[inside]])
        need = np.array([inner.outer_radius(h) for h in hs[inside]])
        if (need <= room + 1e-6).all():
            return float(z)
    return float(outer.height)


def _add_shell(body: mujoco.MjsBody, name: str, s: Shell, rgba: tuple[float, float, float, float]) -> None:
    """Bottom disc, tilted wall plates standing on it and (for bowls) a vertical lip, all primitive geoms."""
    common = {"condim": 4, "friction": _FRICTION, "rgba": rgba, "solref": _SOLREF, "solimp": _SOLIMP}
    body.add_geom(name=f"{name}/bottom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=(s.bottom_radius, s.wall / 2, 0), pos=(0, 0, s.wall / 2), **common)
    taper_h = s.height - s.lip
    z0 = s.wall  # walls stand on the bottom disc, so only the disc touches the table
    tilt = math.atan2(s.top_radius - s.bottom_radius, taper_h)
    wall_len = (taper_h - z0) / math.cos(tilt)
    zm = 0.5 * (z0 + taper_h)
    mid_r = s.outer_radius(zm) - 0.5 * s.wall / math.cos(tilt)
    half_w = s.outer_radius(zm) * math.tan(math.pi / _SEGMENTS) * 1.02
    for i in range(_SEGMENTS):
        a = 2 * math.pi * i / _SEGMENTS
        # plate frame: x radial (thickness), y tangential (width), z along the wall, top tilted outward
        rot = np.zeros(4)
        mujoco.mju_euler2Quat(rot, np.array([a, tilt, 0.0]), "zyx")
        body.add_geom(name=f"{name}/wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=(s.wall / 2, half_w, wall_len / 2),
                      pos=(mid_r * math.cos(a), mid_r * math.sin(a), zm), quat=rot, **common)
        if s.lip > 0:
            lip_r = s.top_radius - s.wall / 2
            body.add_geom(name=f"{name}/lip{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=(s.wall / 2, s.top_radius * math.tan(math.pi / _SEGMENTS) * 1.02, s.lip / 2),
                          pos=(lip_r * math.cos(a), lip_r * math.sin(a), taper_h + s.lip / 2),
                          quat=(math.cos(a / 2), 0, 0, math.sin(a / 2)), **common)


def _shell_inertia(s: Shell) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Approximate centre of mass and diagonal inertia of a thin tapered shell."""
    r = 0.5 * (s.bottom_radius + s.top_radius)
    com = (0.0, 0.0, 0.45 * s.height)
    ixx = s.mass * (0.5 * r * r + s.height * s.height / 12)
    izz = s.mass * r * r
    return com, (ixx, ixx, izz)


def add_objects(spec: mujoco.MjSpec) -> None:
    """Add the five tableware pieces as free bodies (placed later by the scenario)."""
    for name in OBJECTS:
        shape = SHAPES[name]
        body = spec.worldbody.add_body(name=name, pos=(0, 0, 0.1))
        body.add_freejoint(name=f"{name}/free")
        if isinstance(shape, Plate):
            body.add_geom(name=f"{name}/disc", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                          size=(shape.radius, shape.thickness / 2, 0), pos=(0, 0, shape.thickness / 2),
                          condim=4, friction=_FRICTION, rgba=shape.rgba, solref=_SOLREF, solimp=_SOLIMP)
            i = shape.mass * shape.radius ** 2
            body.mass = shape.mass
            body.ipos = (0, 0, shape.thickness / 2)
            body.inertia = (i / 4, i / 4, i / 2)
        else:
            rgba = CUP_B_RGBA if name == "cup_b" else shape.rgba
            _add_shell(body, name, shape, rgba)
            com, inertia = _shell_inertia(shape)
            body.mass = shape.mass
            body.ipos = com
            body.inertia = inertia
        body.explicitinertial = True
