"""Small planar/spatial geometry helpers shared by the env, the task and the skills."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def yaw_of_quat(q: np.ndarray) -> float:
    """Yaw of a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_of_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def rpy_of_mat(r: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX convention) of a 3x3 rotation matrix."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Rotation angle between two unit quaternions [rad], via 2 acos |<q1, q2>|."""
    dot = abs(float(np.dot(q1, q2)))
    return 2.0 * math.acos(min(1.0, dot))


def to_frame(pose: tuple[float, float, float], x: float, y: float) -> tuple[float, float]:
    """World point (x, y) expressed in the 2D frame ``pose`` = (px, py, yaw)."""
    px, py, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = x - px, y - py
    return c * dx + s * dy, -s * dx + c * dy


def rect_circle_gaps(
    rects: list[tuple[float, float, float, float, float, float]], centers: list[list[float]], radii: list[float]
) -> list[float]:
    """Smallest gap from each circle to any of ``rects`` (negative on overlap), in plain Python.

    Each rect is (px, py, yaw, x_min, x_max, half_width) in its own frame. For the handful of
    obstacles and rectangles of the forklift footprint this beats numpy's per-call overhead.
    """
    frames = [(px, py, math.cos(yaw), math.sin(yaw), x0, x1, hw) for px, py, yaw, x0, x1, hw in rects]
    out = []
    for (cx, cy), r in zip(centers, radii, strict=True):
        best = math.inf
        for px, py, c, s, x0, x1, hw in frames:
            dx, dy = cx - px, cy - py
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            ex = max(x0 - lx, lx - x1, 0.0)
            ey = max(abs(ly) - hw, 0.0)
            best = min(best, math.hypot(ex, ey) - r)
        out.append(best)
    return out
