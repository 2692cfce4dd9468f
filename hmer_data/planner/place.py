"""Rule-based placing: a function of the placing record (perceived pose error, ego, retreat).

From the slot approach pose with the load lifted: drive in while steering the drive axle onto the
slot axis, stop on the slot, lower the forks if the load is aligned, open the clamp once the forks
are down and still, and back out. Every decision reads the record of one instant
(``planner.pipeline.PlacePipeline``): the low-pass filtered pose error, the fork height and
velocity, the clamp, and the distance backed out since the clamp opened. A misaligned load
is reported (the planner lifts, backs off and retries).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmer_data.envs import layout as L
from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import (
    OBS_PLACE_MEMORY,
    OBS_POSE_ERROR_FILTERED,
    OBS_STATE,
    PLACE_MEMORY_NAMES,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    index,
)
from hmer_data.planner import motion
from hmer_data.planner.status import SkillStatus

_DX, _DY, _DYAW, _VALID = (index(POSE_ERROR_NAMES, n) for n in ("dx", "dy", "dyaw", "valid"))
_V = index(STATE_NAMES, "v")
_H = index(STATE_NAMES, "fork_height")
_HV = index(STATE_NAMES, "fork_velocity")
_CLAMP = index(STATE_NAMES, "clamp")
_RETREAT = index(PLACE_MEMORY_NAMES, "retreat_m")

# The load's centre lies this far ahead of the drive axle when seated.
LOAD_AHEAD_OF_AXLE = L.CARRIAGE_X + L.SEAT_IN_CARRIAGE[0] - L.DRIVE_AXLE_X


@dataclass(frozen=True)
class PlaceConfig:
    """Tuning of the rule-based placer."""

    speed: float = 0.35  # [m/s] driving into the bay
    final_speed: float = 0.08
    k_lateral: float = 1.2  # heading command per metre of axle offset from the slot axis
    k_heading: float = 1.5  # yaw rate per radian of heading error
    stop_tol_m: float = 0.01
    still_speed: float = 0.02  # [m/s] the truck has stopped
    align_tol_m: float = 0.035  # before lowering: lateral error allowed
    align_tol_deg: float = 1.5
    at_slot_m: float = 0.06  # |dx| below this: the load is over the slot (lowering may go on)
    settle_tol_m: float = 0.06  # after lowering: beyond this the placement is retried
    settle_tol_deg: float = 3.0
    carry_height: float = 0.15
    down_height: float = 0.05  # forks below this and still: the load stands on the floor
    still_fork_speed: float = 0.01  # [m/s]
    retreat_speed: float = 0.3
    retreat_done_m: float = 1.4  # backed out this far since the release: done (the forks are clear)


PLACE = PlaceConfig()


def _parts(rec: dict[str, np.ndarray]):
    s = rec[OBS_STATE].astype(np.float64)
    f = rec[OBS_POSE_ERROR_FILTERED].astype(np.float64)
    return s, f, f[_VALID] > 0.5, s[_CLAMP] > 0.5


def _lowering(s: np.ndarray, f: np.ndarray, c: PlaceConfig) -> bool:
    """Over the slot with the forks below the carry height: lowering has begun."""
    return abs(f[_DX]) < c.at_slot_m and s[_H] < c.carry_height - 0.015


def _down_and_still(s: np.ndarray, c: PlaceConfig) -> bool:
    return s[_H] < c.down_height and abs(s[_HV]) < c.still_fork_speed and abs(s[_V]) < c.still_speed


def _aligned(f: np.ndarray, c: PlaceConfig) -> bool:
    return abs(f[_DY]) <= c.align_tol_m and abs(f[_DYAW]) <= math.radians(c.align_tol_deg) and abs(f[_DX]) <= 3 * c.stop_tol_m + 0.02


def _settled(f: np.ndarray, c: PlaceConfig) -> bool:
    return math.hypot(f[_DX], f[_DY]) <= c.settle_tol_m and abs(f[_DYAW]) <= math.radians(c.settle_tol_deg)


def place_status(rec: dict[str, np.ndarray], c: PlaceConfig = PLACE) -> SkillStatus:
    """Done once backed out after the release; failed when the load is missing or misaligned."""
    s, f, valid, clamped = _parts(rec)
    if not clamped:
        return SkillStatus(done=bool(rec[OBS_PLACE_MEMORY][_RETREAT] >= c.retreat_done_m))
    if not valid:
        return SkillStatus(failed=True, reason="no_load")
    if _lowering(s, f, c):
        if _down_and_still(s, c) and not _settled(f, c):
            return SkillStatus(failed=True, reason="misaligned_after_lowering")
        return SkillStatus()
    stopped_on_slot = -f[_DX] <= c.stop_tol_m and abs(s[_V]) <= c.still_speed and s[_H] >= c.carry_height - 0.01
    if stopped_on_slot and not _aligned(f, c):
        return SkillStatus(failed=True, reason="misaligned")
    return SkillStatus()


def place_action(rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: PlaceConfig = PLACE) -> np.ndarray:
    """The rule-based placer's action on one record (the clamp as a level: +1 closed, -1 open)."""
    s, f, valid, clamped = _parts(rec)
    up, down = env_cfg.h_dot_max, -env_cfg.h_dot_max
    withdraw = motion.action(env_cfg, v=-c.retreat_speed, h_dot=down, clamp=-1.0)
    if not clamped:
        return withdraw  # released (or never held): forks down, back out
    if not valid:
        return motion.action(env_cfg, clamp=1.0)  # clamped without a load: report, hold
    if _lowering(s, f, c):
        if not _down_and_still(s, c):
            return motion.action(env_cfg, h_dot=down, clamp=1.0)
        return motion.action(env_cfg, clamp=-1.0 if _settled(f, c) else 1.0)
    lift = up if s[_H] < c.carry_height - 0.01 else 0.0
    remaining = -f[_DX]
    if remaining > c.stop_tol_m:
        # Axle offset from the slot axis: the load sits LOAD_AHEAD_OF_AXLE ahead of the axle.
        axle_dy = f[_DY] - LOAD_AHEAD_OF_AXLE * math.sin(f[_DYAW])
        heading_cmd = -math.atan(c.k_lateral * axle_dy)
        omega = c.k_heading * (heading_cmd - f[_DYAW])
        v = max(c.final_speed, min(c.speed, 0.6 * remaining))
        return motion.action(env_cfg, v=v, omega=max(-0.3, min(0.3, omega)), h_dot=lift, clamp=1.0)
    if abs(s[_V]) > c.still_speed or lift:
        return motion.action(env_cfg, h_dot=lift, clamp=1.0)  # stop on the slot, finish lifting
    if _aligned(f, c):
        return motion.action(env_cfg, h_dot=down, clamp=1.0)  # start lowering
    return motion.action(env_cfg, clamp=1.0)  # misaligned: the status reports it
