"""Truth of "arrange the tableware" from object poses: subtask and task success, fallen cups, the oracle's choices.

Goal state: the large bowl on the plate, the small bowl in the large bowl, one cup in the other, nothing fallen.
``next_subtask`` is the oracle Brain's logic and ``subtask_progress`` the oracle Critic's; both read only the
privileged truth (object poses) and the proprio state. Every subtask string comes from the vocabulary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from robot_agent.twin import geometry, kinematics
from robot_agent.twin.scenarios import SCENARIOS
from robot_agent.twin.tableware import (
    CUP,
    CUPS,
    LARGE_BOWL,
    PLATE,
    SHAPES,
    SMALL_BOWL,
    Shell,
    footprint_radius,
    nest_offset,
)
from robot_agent.twin.tableware import height as shape_height
from trisystem.observation import PrivilegedTruth
from trisystem.vocabulary import Subtask, Vocabulary

__all__ = ["SCENARIOS", "FALLEN_TILT", "UPRIGHT_TILT", "annotate", "fallen_objects", "next_subtask",
           "subtask_progress", "subtask_succeeded", "task_succeeded", "goal_checks", "tilt_of", "choose_arm",
           "cup_roles", "explicit_phrasing", "subtask_arm"]

FALLEN_TILT = math.radians(60)  # beyond this an object counts as fallen
UPRIGHT_TILT = math.radians(20)  # within this an object counts as standing (placement success)
RELEASED = 0.6  # normalized gripper opening above which the gripper has let go
CLEAR = 0.05  # grasp centre this far (m) from the object: the arm has withdrawn

NEST_CUP = nest_offset(CUP, CUP)
NEST_SMALL = nest_offset(SMALL_BOWL, LARGE_BOWL)


def tilt_of(quat: Sequence[float]) -> float:
    """Tilt (rad) of a (w, x, y, z) orientation from upright."""
    return geometry.tilt(np.asarray(quat, dtype=float))


def _pos(truth: PrivilegedTruth, name: str) -> np.ndarray:
    return np.asarray(truth.pose(name).position, dtype=float)


def _tilt(truth: PrivilegedTruth, name: str) -> float:
    return tilt_of(truth.pose(name).quaternion)


def fallen_objects(truth: PrivilegedTruth) -> list[str]:
    """Objects tilted more than 60° from upright."""
    return [o.name for o in truth.objects if tilt_of(o.quaternion) > FALLEN_TILT]


def _on(truth: PrivilegedTruth, top: str, bottom: str, xy_tol: float, dz: float, dz_tol: float) -> bool:
    p, q = _pos(truth, top), _pos(truth, bottom)
    return (geometry.horizontal_distance(p, q) <= xy_tol and abs((p[2] - q[2]) - dz) <= dz_tol
            and _tilt(truth, top) <= UPRIGHT_TILT and _tilt(truth, bottom) <= UPRIGHT_TILT)


# Height tolerances are tight enough that an object still held at its release height does not count as placed.
def large_bowl_on_plate(truth: PrivilegedTruth) -> bool:
    return _on(truth, "large_bowl", "plate", 0.035, PLATE.thickness, 0.004)


def small_bowl_in_large(truth: PrivilegedTruth) -> bool:
    return _on(truth, "small_bowl", "large_bowl", 0.03, NEST_SMALL, 0.005)


def cup_in_cup(truth: PrivilegedTruth) -> bool:
    return any(_on(truth, a, b, 0.012, NEST_CUP, 0.007) for a, b in (CUPS, CUPS[::-1]))


def cups_standing(truth: PrivilegedTruth) -> bool:
    return all(_tilt(truth, c) <= UPRIGHT_TILT for c in CUPS)


def goal_checks(truth: PrivilegedTruth) -> dict[str, bool]:
    """Each goal condition by the object it moves."""
    return {"large_bowl": large_bowl_on_plate(truth), "small_bowl": small_bowl_in_large(truth),
            "cup": cup_in_cup(truth)}


def _vocab(vocab: Vocabulary | None) -> Vocabulary:
    if vocab is None:
        from trisystem import vocabulary

        return vocabulary.load()
    return vocab


def _check(sub: Subtask, truth: PrivilegedTruth) -> bool:
    if sub.recovery:
        return not fallen_objects(truth) and cups_standing(truth)
    return goal_checks(truth)[sub.object]


def subtask_succeeded(subtask: str, truth: PrivilegedTruth, vocab: Vocabulary | None = None) -> bool:
    """Whether ``subtask``'s goal holds in ``truth`` (arm-explicit phrasings share their base's goal).

    The terminal subtask succeeds when the whole task does; ``KeyError`` for a string not in the vocabulary.
    """
    v = _vocab(vocab)
    if subtask == v.terminal:
        return task_succeeded(truth)
    return _check(v.base_of(subtask), truth)


def task_succeeded(truth: PrivilegedTruth) -> bool:
    """The whole goal state holds and nothing has fallen."""
    return all(goal_checks(truth).values()) and not fallen_objects(truth)


# ---- which arm, which cup --------------------------------------------------------------------------------------
def choose_arm(points: Sequence[np.ndarray]) -> str:
    """The arm that reaches all ``points`` with the largest margin (by reachability, not proximity alone)."""
    return max(geometry.ARMS, key=lambda arm: min(geometry.reach_margin(arm, p) for p in points))


def cup_roles(truth: PrivilegedTruth, arm: str | None = None, side: str | None = None) -> tuple[str, str]:
    """(moved cup, base cup). ``side`` names the moved cup by position ("left" = smaller x); otherwise the cup
    nearer the serving arm moves into the other."""
    a, b = CUPS
    pa, pb = _pos(truth, a), _pos(truth, b)
    if side is not None:
        left, right = (a, b) if pa[0] <= pb[0] else (b, a)
        return (left, right) if side == "left" else (right, left)
    arm = arm or choose_arm([pa, pb])
    base = geometry.base_xy(arm)
    da, db = np.linalg.norm(pa[:2] - base), np.linalg.norm(pb[:2] - base)
    return (a, b) if da <= db else (b, a)


def holding_arm(truth: PrivilegedTruth, state: np.ndarray, names: Sequence[str]) -> str | None:
    """The arm whose closed gripper is at one of ``names`` (it holds it), if any."""
    frames = kinematics.grasp_frames(state)
    for arm in geometry.ARMS:
        g = frames[arm]
        if not 0.05 < g.gripper < RELEASED + 0.3:
            continue
        for n in names:
            shape = SHAPES[n]
            o = truth.pose(n)
            centre = np.asarray(o.position) + 0.5 * shape_height(n) * geometry.up_axis(np.asarray(o.quaternion))
            if np.linalg.norm(g.position - centre) < footprint_radius(n) + 0.03 and isinstance(shape, Shell):
                return arm
    return None


def goal_objects(goal: str) -> tuple[str, ...]:
    """The objects a goal of ``goal_checks`` names ("cup": either cup)."""
    return CUPS if goal == "cup" else (goal,)


def subtask_objects(sub: Subtask) -> tuple[str, ...]:
    """The objects a subtask may move."""
    return goal_objects(sub.object)


def subtask_arm(sub: Subtask, truth: PrivilegedTruth, state: np.ndarray | None = None) -> str:
    """The arm serving ``sub``: named by an arm-explicit phrasing; else the arm already holding its object
    (when ``state`` is given), so the choice does not flip mid-carry; else chosen by reachability."""
    if sub.arm:
        return sub.arm
    if state is not None:
        holder = holding_arm(truth, state, subtask_objects(sub))
        if holder is not None:
            return holder
    if sub.recovery:
        fallen = [c for c in fallen_objects(truth) if c in CUPS] or list(CUPS)
        return choose_arm([_pos(truth, fallen[0])])
    if sub.object == "cup":
        return choose_arm([_pos(truth, c) for c in CUPS])
    target = "plate"
    return choose_arm([_pos(truth, sub.object), _pos(truth, target)])


def explicit_phrasing(v: Vocabulary, base: Subtask, truth: PrivilegedTruth, arm: str | None = None) -> str:
    """The arm-explicit phrasing of ``base`` (side and arm) for ``arm``, by default the arm that would serve it."""
    arm = arm or subtask_arm(base, truth)
    side = None
    if base.object == "cup" and not base.recovery:
        moved, other = cup_roles(truth, arm=arm)
        side = "left" if _pos(truth, moved)[0] <= _pos(truth, other)[0] else "right"
    for s in v.arm_explicit:
        if s.base == base.text and s.arm == arm and s.side == side:
            return s.text
    raise KeyError(f"no arm-explicit phrasing of {base.text!r} for arm {arm} side {side}")


def next_subtask(truth: PrivilegedTruth, memory: str = "", vocab: Vocabulary | None = None,
                 arm_explicit: bool = False) -> str:
    """The oracle Brain: the recovery subtask while a cup lies fallen, else the first unmet goal (large bowl,
    small bowl, cup), else the vocabulary's terminal subtask. ``memory`` is accepted for the Brain's signature;
    the truth already says what is done."""
    v = _vocab(vocab)
    del memory
    recovery = next(s for s in v.subtasks if s.recovery)
    if any(c in CUPS for c in fallen_objects(truth)):
        chosen = recovery
    else:
        done = goal_checks(truth)
        chosen = next((s for s in v.subtasks if not s.recovery and not done[s.object]), None)
        if chosen is None:
            return v.terminal
    return explicit_phrasing(v, chosen, truth) if arm_explicit else chosen.text


def annotate(truth: PrivilegedTruth, vocab: Vocabulary | None = None) -> PrivilegedTruth:
    """``truth`` with the task fields filled in from its object poses."""
    v = _vocab(vocab)
    done = goal_checks(truth)
    completed = tuple(s.text for s in v.subtasks if not s.recovery and done[s.object])
    fallen = tuple(fallen_objects(truth))
    return PrivilegedTruth(scenario=truth.scenario, objects=truth.objects,
                           subtask_in_progress=next_subtask(truth, "", v), completed_subtasks=completed,
                           fallen_objects=fallen, task_success=all(done.values()) and not fallen,
                           sim_time=truth.sim_time, push_time=truth.push_time)


# ---- the oracle Critic's progress ------------------------------------------------------------------------------
def _approach(d: float) -> float:
    """0..1 as the grasp centre closes in on the object (0 at >= 0.45 m)."""
    return float(np.clip(1.0 - d / 0.45, 0.0, 1.0))


def subtask_progress(subtask: str, truth: PrivilegedTruth, state: np.ndarray,
                     vocab: Vocabulary | None = None) -> float:
    """Progress of ``subtask`` in [0, 1] from truth and state (the oracle Critic).

    0.00-0.30 approaching the object, 0.30-0.45 lifting it, 0.45-0.90 carrying it to the goal (or righting it),
    0.90-0.94 goal reached but still held, >= 0.96 only once the goal holds, the gripper has opened and the arm
    has withdrawn. Rises steadily while a working expert executes, so stagnation does not fire on it.
    """
    v = _vocab(vocab)
    if subtask == v.terminal:
        return 1.0 if task_succeeded(truth) else 0.0
    sub = v.get(subtask)
    base = v.base_of(subtask)
    arm = subtask_arm(sub, truth, state)
    frames = kinematics.grasp_frames(state)
    g = frames[arm]
    if base.recovery:
        fallen = [c for c in CUPS if _tilt(truth, c) > UPRIGHT_TILT]
        obj = fallen[0] if fallen else min(CUPS, key=lambda c: np.linalg.norm(_pos(truth, c) - g.position))
    elif base.object == "cup":
        lifted = [c for c in CUPS if _pos(truth, c)[2] > 0.015]
        # the moved cup: the one off the table (carried, or nested in the other), else the one the arm will take
        obj = max(lifted, key=lambda c: _pos(truth, c)[2]) if lifted else cup_roles(truth, arm=arm, side=sub.side)[0]
    else:
        obj = base.object
    p = _pos(truth, obj)
    centre = p + np.array([0, 0, 0.03])
    d = float(np.linalg.norm(g.position - centre))
    if _check(base, truth):
        withdrawn = d > CLEAR + 0.04 and g.gripper >= RELEASED
        if withdrawn:
            return float(np.clip(0.96 + 0.04 * min(1.0, (d - CLEAR - 0.04) / 0.1), 0.96, 1.0))
        return 0.90 + 0.04 * min(1.0, g.gripper)
    lifted = p[2] > 0.015 and not base.recovery
    if base.recovery:
        upright = 1.0 - min(_tilt(truth, obj), math.pi / 2) / (math.pi / 2)
        if upright > 0.02 and d < 0.08:
            return 0.45 + 0.44 * upright
        return 0.30 * _approach(d) + (0.1 if d < 0.05 else 0.0)
    if lifted and d < 0.12:
        target = _pos(truth, "plate") if base.object == "large_bowl" else \
            _pos(truth, "large_bowl") if base.object == "small_bowl" else \
            _pos(truth, CUPS[1 - CUPS.index(obj)])
        horiz = geometry.horizontal_distance(p, target)
        lift = min(1.0, (p[2] - 0.015) / 0.06)
        carry = float(np.clip(1.0 - horiz / 0.5, 0.0, 1.0))
        return 0.30 + 0.15 * lift + 0.44 * carry
    return 0.30 * _approach(d)
