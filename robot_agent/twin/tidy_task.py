"""Truth of "tidy up the desk" from the twin's state: is the bag's mouth open, is an object inside the bag and
resting there, and the task's success.

Measures, stated once here:

- **Mouth open**: the mouth's two edges (bottom and top layer) are at least ``MOUTH_GAP_OPEN`` (7 cm, a bottle's
  5.6 cm diameter plus margin) apart at some column of the mesh, and the rim encloses at least
  ``MOUTH_AREA_OPEN`` (60 cm²; the norm of the rim loop's vector area, so a mouth pinched shut encloses ~0).
- **Inside the bag**: the object's centre has generalized winding number above 1/2 with respect to the bag's
  surface closed by a fan across its mouth (1 inside a closed surface, 0 outside; robust to the bag's folds).
- **Resting**: the object moves slower than ``REST_SPEED`` and no grasp centre is within ``RELEASE_CLEAR`` of it.
- **Task success**: both bottles and the tissue inside and resting. The first subtask's goal (the open mouth) is
  a means: an object can only be inside once the mouth was open, and the bag may sag over its contents after.

The subtasks' goals are keyed by their vocabulary ``object``: ``bag`` (mouth open), ``bottle_1`` / ``bottle_2``
(at least one / both bottles inside: "the first bottle" is whichever goes in first) and ``tissue``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_agent.twin.tidy_desk import BOTTLES, TISSUE, BagMesh

MOUTH_GAP_OPEN = 0.07  # m
MOUTH_AREA_OPEN = 0.006  # m²
REST_SPEED = 0.03  # m/s
RELEASE_CLEAR = 0.08  # m
INSIDE_WINDING = 0.5


@dataclass(frozen=True)
class DeskState:
    """The privileged truth the checks read: bag vertices (numbered as ``BagMesh``), object centres (world, m),
    their speeds (m/s), the grasp centres, and the tissue's extent along x, y, z (m)."""

    bag: np.ndarray
    centres: dict[str, np.ndarray]
    speeds: dict[str, float]
    grippers: dict[str, np.ndarray]
    tissue_extent: np.ndarray


# ---- the mouth -------------------------------------------------------------------------------------------------
def mouth_rim(mesh: BagMesh) -> np.ndarray:
    """Vertex ids of the mouth's closed rim: the bottom edge left to right, then the top edge back."""
    return np.concatenate([mesh.mouth_bottom, mesh.mouth_top[-2:0:-1]])


def mouth_gap(bag: np.ndarray, mesh: BagMesh) -> float:
    """Largest distance (m) between the mouth's bottom and top edge at the same column."""
    inner = slice(1, len(mesh.mouth_top) - 1)
    return float(np.linalg.norm(bag[mesh.mouth_top[inner]] - bag[mesh.mouth_bottom[inner]], axis=1).max())


def mouth_area(bag: np.ndarray, mesh: BagMesh) -> float:
    """Area (m²) the mouth's rim encloses: the norm of the rim polygon's vector area."""
    p = bag[mouth_rim(mesh)]
    return float(0.5 * np.linalg.norm(np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)))


def mouth_open(bag: np.ndarray, mesh: BagMesh) -> bool:
    """The mouth is open wide enough to put a bottle in."""
    return mouth_gap(bag, mesh) >= MOUTH_GAP_OPEN and mouth_area(bag, mesh) >= MOUTH_AREA_OPEN


# ---- inside ----------------------------------------------------------------------------------------------------
def closed_surface(bag: np.ndarray, mesh: BagMesh) -> tuple[np.ndarray, np.ndarray]:
    """The bag's triangles (without the lip) plus a fan from the rim's centroid across the mouth: (verts, tris)."""
    rim = mouth_rim(mesh)
    centre = len(bag)
    verts = np.vstack([bag, bag[rim].mean(axis=0, keepdims=True)])
    # the fan's orientation matches the bag's triangles (the bottom layer's normals point out of the bag)
    fan = np.column_stack([np.full(len(rim), centre), np.roll(rim, -1), rim])
    return verts, np.vstack([mesh.triangles[:len(mesh.triangles) - mesh.n_lip], fan])


def winding_number(point: np.ndarray, verts: np.ndarray, tris: np.ndarray) -> float:
    """Generalized winding number of ``point`` for a triangle surface (solid angles summed over 4π)."""
    a, b, c = (verts[tris[:, k]] - point for k in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
        + np.einsum("ij,ij->i", c, a) * lb
    return float(2.0 * np.arctan2(num, den).sum() / (4.0 * np.pi))


def inside_bag(point: np.ndarray, bag: np.ndarray, mesh: BagMesh) -> bool:
    """Whether ``point`` lies inside the bag's volume (closed across the mouth)."""
    verts, tris = closed_surface(bag, mesh)
    return abs(winding_number(np.asarray(point, dtype=float), verts, tris)) > INSIDE_WINDING


def resting(state: DeskState, name: str) -> bool:
    """The object is still and no gripper is at it."""
    c = state.centres[name]
    clear = all(np.linalg.norm(g - c) > RELEASE_CLEAR for g in state.grippers.values())
    return state.speeds[name] < REST_SPEED and clear


def in_bag_and_resting(state: DeskState, name: str, mesh: BagMesh) -> bool:
    """The object's centre is inside the bag and it rests there."""
    return inside_bag(state.centres[name], state.bag, mesh) and resting(state, name)


# ---- goals -----------------------------------------------------------------------------------------------------
def goal_checks(state: DeskState, mesh: BagMesh) -> dict[str, bool]:
    """Each subtask goal by its vocabulary ``object``."""
    bottles_in = sum(in_bag_and_resting(state, b, mesh) for b in BOTTLES)
    return {"bag": mouth_open(state.bag, mesh), "bottle_1": bottles_in >= 1, "bottle_2": bottles_in >= 2,
            "tissue": in_bag_and_resting(state, TISSUE, mesh)}


def task_succeeded(state: DeskState, mesh: BagMesh) -> bool:
    """Both bottles and the tissue are inside the bag and resting."""
    g = goal_checks(state, mesh)
    return g["bottle_2"] and g["tissue"]
