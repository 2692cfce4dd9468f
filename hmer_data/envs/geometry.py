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


def rect_circle_distance(
    pose: tuple[float, float, float], x_range: tuple[float, float], half_width: float, centers: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """Signed-ish distance from circles to a rectangle given in the frame ``pose``.

    The rectangle spans ``x_range`` along the frame's x axis and +-``half_width`` along y. Returns,
    per circle, the Euclidean gap between the rectangle and the circle's rim (negative when they
    overlap; inside the rectangle the value is -radius or less).
    """
    px, py, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = centers - np.array([px, py])
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    ex = np.maximum(np.maximum(x_range[0] - lx, lx - x_range[1]), 0.0)
    ey = np.maximum(np.abs(ly) - half_width, 0.0)
    return np.hypot(ex, ey) - radii
