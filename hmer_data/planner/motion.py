"""Shared helpers of the rule-based skills: actions in physical units, LiDAR points, poses."""

from __future__ import annotations

import math

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.geometry import wrap_angle
from hmer_data.envs.layout import DRIVE_AXLE_X, LIDAR_POS, Pose2D
from hmer_data.keys import LIDAR_BEAMS

BEAM_ANGLES = np.arange(LIDAR_BEAMS) * (2 * math.pi / LIDAR_BEAMS)


def action(cfg: EnvConfig, v: float = 0.0, omega: float = 0.0, h_dot: float = 0.0, clamp: float = 0.0) -> np.ndarray:
    """An env action from physical commands [m/s, rad/s, m/s] and a clamp command in [-1, 1]."""
    a = np.array([v / cfg.v_max, omega / cfg.omega_max, h_dot / cfg.h_dot_max, clamp], dtype=np.float32)
    return np.clip(a, -1.0, 1.0)


def axle_of(pose: Pose2D) -> tuple[float, float]:
    """World position of the drive axle (the vehicle's rotation centre)."""
    x, y, yaw = pose
    return x + DRIVE_AXLE_X * math.cos(yaw), y + DRIVE_AXLE_X * math.sin(yaw)


def base_of_axle(axle: tuple[float, float], yaw: float) -> Pose2D:
    return axle[0] - DRIVE_AXLE_X * math.cos(yaw), axle[1] - DRIVE_AXLE_X * math.sin(yaw), yaw


def lidar_points_body(ranges: np.ndarray, max_range: float) -> np.ndarray:
    """Returns of a scan as (N, 2) points in the body frame (beams at max range dropped)."""
    hit = ranges < max_range - 1e-3
    r = ranges[hit].astype(np.float64)
    a = BEAM_ANGLES[hit]
    return np.stack([LIDAR_POS[0] + r * np.cos(a), LIDAR_POS[1] + r * np.sin(a)], axis=1)


def body_to_world(pose: Pose2D, pts: np.ndarray) -> np.ndarray:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], axis=1)


def world_to_body(pose: Pose2D, pts: np.ndarray) -> np.ndarray:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = pts - np.array([x, y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def turn_rate(err: float, gain: float, limit: float, minimum: float = 0.05) -> float:
    """A proportional yaw-rate command with saturation and a small floor to finish turns."""
    w = gain * wrap_angle(err)
    if abs(w) < minimum and abs(err) > 1e-3:
        w = math.copysign(minimum, w)
    return max(-limit, min(limit, w))
