"""The objects of "tidy up the desk" (paper §4.1, second task): a thin plastic trash bag, two clear plastic bottles
and a crumpled tissue, added to the same ALOHA cell as the tableware (``scene.build_spec(add_objects=...)``).

The bag is one MuJoCo flex (a 2-D shell): a flattened tube sealed along its two sides and its bottom, open at the
mouth. Its two layers are triangulated grids sharing the seam vertices, so it folds, drapes and opens like a bag;
its rest shape is the flat bag, and a layout crumples or folds it by moving the vertices at reset. The bottles are
rigid bodies of primitive geoms, tinted and mostly transparent. The tissue is a small 3-D flex (a jittered
ball of tetrahedra) with trilinear dofs: eight corner nodes, 24 dofs, so it squashes and springs back cheaply.

Flex contacts are limited by MuJoCo to 50 per (flex, geom) pair (``mjMAXCONPAIR``, the deepest and most spread
out kept). A flat bag on the table box would reach that at once and sink between the kept contacts, so the flexes
touch the table through an invisible plane at the table top instead (one contact per vertex, cheap) and the
table box is masked off for them with contact bits. Flex contacts take the flex's parameters (priority 1): with
the fingers' condim 4 (torsional friction) a finger touching the bag made the simulation diverge within a step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from robot_agent.twin import scene

BAG = "bag"
BOTTLES = ("bottle_a", "bottle_b")
TISSUE = "tissue"

# Contact bits. Every stock geom (arms, table, floor) has contype = conaffinity = 1. The flexes have contype
# FLEX_BIT and conaffinity FLEX_BIT | DESK_BIT, so they miss the table box; the arms' and bottles' geoms add
# FLEX_BIT to their affinity, so they touch the flexes; the desk plane has DESK_BIT only, so it touches the flexes
# and nothing else.
FLEX_BIT = 2
DESK_BIT = 4

_FRICTION = (1.0, 0.02, 0.0001)
_SOLREF = (0.005, 1.0)
_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)


@dataclass(frozen=True)
class BagConfig:
    """The trash bag: size, mesh resolution and material.

    ``nx`` x ``ny`` vertices per layer (across the width, along the length); the two layers share the seams, and
    the bottom layer has one more row, a ``lip`` beyond the top layer's edge at the mouth (as on many real bags):
    the top edge can then be pinched alone. The flex has ``nx*(ny+1) + (nx-2)*(ny-1)`` vertices: at most 50 lie
    on the desk, MuJoCo's cap of contacts per (flex, geom) pair. ``gap`` is the rest distance between the layers.
    """

    width: float = 0.24
    length: float = 0.28
    nx: int = 5
    ny: int = 6
    lip: float = 0.03
    gap: float = 0.004
    mass: float = 0.03
    radius: float = 0.002
    young: float = 5e4
    poisson: float = 0.3
    thickness: float = 5e-4
    damping: float = 2e-3
    elastic2d: str = "both"  # MuJoCo's shell model: stretching and bending
    selfcollide: str = "sap"
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.12, 0.13, 0.16, 1.0)


@dataclass(frozen=True)
class BottleShape:
    """A clear plastic bottle: a cylinder body, a tapered shoulder, a neck and a cap."""

    radius: float = 0.028
    body_height: float = 0.12
    shoulder_height: float = 0.025
    neck_radius: float = 0.012
    neck_height: float = 0.02
    cap_height: float = 0.012
    mass: float = 0.03
    rgba: tuple[float, float, float, float] = (0.78, 0.9, 0.97, 0.35)
    cap_rgba: tuple[float, float, float, float] = (0.15, 0.4, 0.85, 1.0)

    @property
    def height(self) -> float:
        return self.body_height + self.shoulder_height + self.neck_height + self.cap_height


@dataclass(frozen=True)
class TissueConfig:
    """The crumpled tissue: a jittered ball of tetrahedra (``rings`` x ``segments`` surface vertices)."""

    radius: float = 0.022
    squash: float = 0.75  # vertical semi-axis / horizontal
    jitter: float = 0.22  # radial noise, as a fraction of the radius: the crumples
    rings: int = 5
    segments: int = 8
    mass: float = 0.004
    young: float = 3e3
    poisson: float = 0.2
    damping: float = 0.01
    seed: int = 7  # the crumple pattern (fixed: the same tissue in every episode)
    rgba: tuple[float, float, float, float] = (0.96, 0.96, 0.94, 1.0)


@dataclass(frozen=True)
class TidyDeskConfig:
    """Everything the objects of the task are made of."""

    bag: BagConfig = field(default_factory=BagConfig)
    bottle: BottleShape = field(default_factory=BottleShape)
    tissue: TissueConfig = field(default_factory=TissueConfig)


# ---- the bag mesh ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BagMesh:
    """Rest vertices (bag frame: x across, y from the sealed bottom (0) to the mouth (length), z up), triangles,
    and the vertex ids of each layer and of the mouth's two edges (left to right)."""

    points: np.ndarray  # (n, 3)
    triangles: np.ndarray  # (m, 3): the two layers', then the lip's
    n_lip: int  # the last ``n_lip`` triangles are the lip's (outside the bag's volume)
    bottom: np.ndarray  # vertex ids of the bottom layer up to the mouth, grid order (ny, nx)
    top: np.ndarray  # vertex ids of the top layer, grid order (ny, nx); seams shared with the bottom layer
    mouth_bottom: np.ndarray
    mouth_top: np.ndarray


def bag_mesh(c: BagConfig) -> BagMesh:
    """The flattened tube of ``c``: two grids sharing their side and bottom seams."""
    if c.nx < 3 or c.ny < 2:
        raise ValueError(f"the bag needs nx >= 3 and ny >= 2 vertices per layer, got {c.nx} x {c.ny}")
    xs = np.linspace(-c.width / 2, c.width / 2, c.nx)
    ys = np.linspace(0.0, c.length, c.ny)
    points: list[tuple[float, float, float]] = []
    bottom = np.empty((c.ny, c.nx), dtype=int)
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            bottom[j, i] = len(points)
            points.append((x, y, 0.0))
    top = bottom.copy()
    for j in range(1, c.ny):
        for i in range(1, c.nx - 1):
            top[j, i] = len(points)
            points.append((xs[i], ys[j], c.gap))
    lip = np.arange(len(points), len(points) + c.nx)
    points += [(x, c.length + c.lip, 0.0) for x in xs]
    tris = []
    for j in range(c.ny - 1):
        for i in range(c.nx - 1):
            a, b, cc, d = bottom[j, i], bottom[j, i + 1], bottom[j + 1, i + 1], bottom[j + 1, i]
            tris += [(a, cc, b), (a, d, cc)]  # normal down (outward for the bottom layer)
            a, b, cc, d = top[j, i], top[j, i + 1], top[j + 1, i + 1], top[j + 1, i]
            tris += [(a, b, cc), (a, cc, d)]  # normal up
    for i in range(c.nx - 1):
        a, b, cc, d = bottom[-1, i], bottom[-1, i + 1], lip[i + 1], lip[i]
        tris += [(a, cc, b), (a, d, cc)]
    return BagMesh(points=np.array(points), triangles=np.array(tris), n_lip=2 * (c.nx - 1), bottom=bottom, top=top,
                   mouth_bottom=bottom[-1].copy(), mouth_top=top[-1].copy())


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in np.asarray(values).ravel())


def _bag_xml(c: BagConfig, mesh: BagMesh) -> str:
    # every vertex carries an equal share of the mass; the bag is thin film, so its inertia box is tiny
    return f"""
<flexcomp name="{BAG}" type="direct" dim="2" point="{_fmt(mesh.points)}" element="{_fmt(mesh.triangles)}"
          radius="{c.radius}" mass="{c.mass}" inertiabox="0.002" rgba="{_fmt(c.rgba)}">
  <contact selfcollide="{c.selfcollide}" internal="false" condim="3" priority="1" friction="{c.friction} 0.005 0.0001"
           contype="{FLEX_BIT}" conaffinity="{FLEX_BIT | DESK_BIT}" solref="0.005 1"
           solimp="0.95 0.99 0.001 0.5 2"/>
  <elasticity young="{c.young}" poisson="{c.poisson}" thickness="{c.thickness}" elastic2d="{c.elastic2d}"
              damping="{c.damping}"/>
</flexcomp>"""


# ---- the tissue mesh ------------------------------------------------------------------------------------------
def tissue_surface(c: TissueConfig) -> tuple[np.ndarray, np.ndarray]:
    """Surface vertices and outward triangles of the crumpled ball, centred on the origin."""
    rng = np.random.default_rng(c.seed)
    verts = [(0.0, 0.0, c.radius * c.squash)]
    for r in range(1, c.rings):
        theta = math.pi * r / c.rings
        for s in range(c.segments):
            phi = 2 * math.pi * (s + 0.5 * (r % 2)) / c.segments
            verts.append((math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)))
    verts.append((0.0, 0.0, -1.0))
    v = np.array(verts, dtype=float)
    v[0] = (0.0, 0.0, 1.0)
    v *= (1.0 + c.jitter * rng.uniform(-1.0, 1.0, size=(len(v), 1)))
    v *= np.array([c.radius, c.radius, c.radius * c.squash])
    tris = []
    seg = c.segments
    for s in range(seg):  # top cap
        tris.append((0, 1 + s, 1 + (s + 1) % seg))
    for r in range(c.rings - 2):
        a0, b0 = 1 + r * seg, 1 + (r + 1) * seg
        for s in range(seg):
            a, a1 = a0 + s, a0 + (s + 1) % seg
            b, b1 = b0 + s, b0 + (s + 1) % seg
            if r % 2 == 0:  # odd rings are shifted half a segment: zig-zag the strip accordingly
                tris += [(a, b, b1), (a, b1, a1)]
            else:
                tris += [(a, b, a1), (a1, b, b1)]
    last, south = 1 + (c.rings - 2) * seg, len(v) - 1
    for s in range(seg):
        tris.append((south, last + (s + 1) % seg, last + s))
    t = np.array(tris)
    # orient every face outward (the ball is star-shaped about its centre)
    for k, (a, b, cc) in enumerate(t):
        n = np.cross(v[b] - v[a], v[cc] - v[a])
        if np.dot(n, v[a] + v[b] + v[cc]) < 0:
            t[k] = (a, cc, b)
    return v, t


def _tissue_xml(c: TissueConfig) -> str:
    v, t = tissue_surface(c)
    # tetrahedra: each surface triangle joined to the centre (the ball is star-shaped about it)
    centre = len(v)
    pts = np.vstack([v, np.zeros((1, 3))])
    tets = np.column_stack([t, np.full(len(t), centre)])
    return f"""
<flexcomp name="{TISSUE}" type="direct" dim="3" dof="trilinear" point="{_fmt(pts)}" element="{_fmt(tets)}"
            radius="0.001" mass="{c.mass}" rgba="{_fmt(c.rgba)}">
    <contact selfcollide="none" internal="false" condim="3" priority="1" friction="1 0.005 0.0001"
             contype="{FLEX_BIT}" conaffinity="{FLEX_BIT | DESK_BIT}" solref="0.005 1"
             solimp="0.95 0.99 0.001 0.5 2"/>
    <elasticity young="{c.young}" poisson="{c.poisson}" damping="{c.damping}"/>
  </flexcomp>"""


# ---- the bottles -----------------------------------------------------------------------------------------------
def _add_bottle(spec: mujoco.MjSpec, name: str, b: BottleShape) -> None:
    body = spec.worldbody.add_body(name=name, pos=(0, 0, 0.2))
    body.add_freejoint(name=f"{name}/free")
    common = {"condim": 4, "friction": _FRICTION, "solref": _SOLREF, "solimp": _SOLIMP}
    body.add_geom(name=f"{name}/body", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=(b.radius, b.body_height / 2, 0),
                  pos=(0, 0, b.body_height / 2), rgba=b.rgba, **common)
    z = b.body_height
    # the shoulder: a cylinder of the mean radius (a cone is not a MuJoCo primitive)
    mean_r = 0.5 * (b.radius + b.neck_radius)
    body.add_geom(name=f"{name}/shoulder", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=(mean_r, b.shoulder_height / 2, 0), pos=(0, 0, z + b.shoulder_height / 2), rgba=b.rgba,
                  **common)
    z += b.shoulder_height
    body.add_geom(name=f"{name}/neck", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=(b.neck_radius, b.neck_height / 2, 0),
                  pos=(0, 0, z + b.neck_height / 2), rgba=b.rgba, **common)
    z += b.neck_height
    body.add_geom(name=f"{name}/cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=(b.neck_radius + 0.002, b.cap_height / 2, 0), pos=(0, 0, z + b.cap_height / 2),
                  rgba=b.cap_rgba, **common)
    # an empty bottle: a thin shell, so its inertia is that of a tube
    body.mass = b.mass
    body.ipos = (0, 0, 0.45 * b.height)
    ixx = b.mass * (0.5 * b.radius ** 2 + b.height ** 2 / 12)
    body.inertia = (ixx, ixx, b.mass * b.radius ** 2)
    body.explicitinertial = True


def add_objects(spec: mujoco.MjSpec, config: TidyDeskConfig = TidyDeskConfig()) -> None:
    """Add the desk plane, the bag, the bottles and the tissue to the cell (placed later by the layout)."""
    for name in BOTTLES:
        _add_bottle(spec, name, config.bottle)
    for geom in spec.geoms:
        if geom.name not in ("table", "floor"):
            geom.conaffinity = geom.conaffinity | FLEX_BIT
    spec.worldbody.add_geom(name="desk", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(0.7, 0.45, 0.01),
                            pos=(0, 0.35, 0), rgba=(0, 0, 0, 0), contype=DESK_BIT, conaffinity=DESK_BIT,
                            condim=3, friction=(0.8, 0.005, 0.0001))
    mesh = bag_mesh(config.bag)
    child = mujoco.MjSpec.from_string(
        f"<mujoco><worldbody>{_bag_xml(config.bag, mesh)}{_tissue_xml(config.tissue)}</worldbody></mujoco>")
    spec.attach(child, frame=spec.worldbody.add_frame(), prefix="")


@dataclass(frozen=True)
class SolverConfig:
    """Solver settings of the tidy-desk scene, chosen by measurement (the twin README's table): CG solves a step
    with the bag's self-contacts in well under half of Newton's time, and a 2.5 ms step (20 per control period,
    the tableware's is 2 ms) buys the last third needed for real time with the cameras rendered; the arms, the
    pinch that opens the bag and the bottle and tissue grasps behave the same at both steps."""

    solver: str = "CG"
    iterations: int = 100
    timestep: float = 0.0025  # s; the control period (50 ms) must be a whole number of them


def build_spec(config: TidyDeskConfig = TidyDeskConfig(), solver: SolverConfig = SolverConfig(),
               image_size: int = 224) -> mujoco.MjSpec:
    """The ALOHA cell of ``scene`` with the tidy-desk objects instead of the tableware."""
    spec = scene.build_spec(scene.SceneConfig(image_size=image_size), lambda s: add_objects(s, config))
    spec.option.solver = getattr(mujoco.mjtSolver, f"mjSOL_{solver.solver.upper()}")
    spec.option.iterations = solver.iterations
    spec.option.timestep = solver.timestep
    return spec


def build_model(config: TidyDeskConfig = TidyDeskConfig(), solver: SolverConfig = SolverConfig(),
                image_size: int = 224) -> mujoco.MjModel:
    """Compile the tidy-desk scene."""
    return build_spec(config, solver, image_size).compile()
