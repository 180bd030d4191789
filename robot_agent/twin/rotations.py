"""Rotation helpers of the scripted expert's grasp and carry poses (3x3 matrices and (w, x, y, z) quaternions)."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def top_down(yaw: float) -> np.ndarray:
    """Gripper pointing down, its closing (y) axis horizontal at heading ``yaw``."""
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return np.column_stack([x, y, np.cross(x, y)])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, axis / (np.linalg.norm(axis) + 1e-12), angle)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, q)
    return r.reshape(3, 3)


def rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to ``b``."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        return np.eye(3)
    return axis_angle(axis, math.atan2(s, c))


def angle_between(ra: np.ndarray, rb: np.ndarray) -> float:
    return float(math.acos(np.clip((np.trace(ra.T @ rb) - 1) / 2, -1.0, 1.0)))


def quat(r: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(9))
    return q


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Rotation matrix interpolated between quaternions ``q0`` and ``q1``."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)
    q /= np.linalg.norm(q)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, q)
    return r.reshape(3, 3)
