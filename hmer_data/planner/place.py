"""Rule-based placing: a heuristic controller on the perceived pose error of the load.

From the slot approach pose with the load lifted: drive in while steering the drive axle onto
the slot axis, stop on the slot, check the alignment (back off and retry if it is off), lower the
forks, open the clamp and back out until the forks are clear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmer_data.envs import layout as L
from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.layout import Pose2D
from hmer_data.keys import OBS_POSE_ERROR, OBS_STATE, POSE_ERROR_NAMES, STATE_NAMES, Expert, index
from hmer_data.planner import motion
from hmer_data.planner.skill import SkillStatus

_DX, _DY, _DYAW, _VALID = (index(POSE_ERROR_NAMES, n) for n in ("dx", "dy", "dyaw", "valid"))
_V = index(STATE_NAMES, "v")
_H = index(STATE_NAMES, "fork_height")
_CLAMP = index(STATE_NAMES, "clamp")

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
    align_tol_m: float = 0.035  # before lowering: lateral error allowed
    align_tol_deg: float = 1.5
    settle_tol_m: float = 0.06  # after lowering: beyond this the placement is retried
    settle_tol_deg: float = 3.0
    retreat: float = 1.4  # [m] backing out after release until the forks are clear
    retry_backoff: float = 1.2  # [m] backing off before another attempt
    max_retries: int = 0  # retries belong to the planner (FSM); the skill reports failure
    carry_height: float = 0.15
    give_up_s: float = 80.0


class RulePlacer:
    """Approach -> align check -> lower -> release -> retreat (with bounded retries)."""

    expert = Expert.PLACE

    def __init__(self, env_cfg: EnvConfig, cfg: PlaceConfig | None = None):
        self.env_cfg = env_cfg
        self.cfg = cfg or PlaceConfig()
        self.dt = 1.0 / env_cfg.control_hz
        self.reset(None)

    def reset(self, goal: Pose2D | None) -> None:
        self.status = SkillStatus()
        self.phase = "approach"
        self.phase_t = 0.0
        self.elapsed = 0.0
        self.retries = 0
        self.travel = 0.0
        self.filtered: np.ndarray | None = None

    def _to(self, phase: str) -> None:
        self.phase, self.phase_t, self.travel = phase, 0.0, 0.0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.elapsed += self.dt
        self.phase_t += self.dt
        state = obs[OBS_STATE]
        self.travel += float(state[_V]) * self.dt
        if self.elapsed > self.cfg.give_up_s:
            self.status = SkillStatus(failed=True, reason=f"place_timeout_{self.phase}")
            return motion.action(self.env_cfg)
        err = obs[OBS_POSE_ERROR]
        if err[_VALID] > 0.5:
            # Light low-pass filter on the perceived error: the controller acts on centimetres.
            e = err[:6].astype(np.float64)
            self.filtered = e if self.filtered is None else 0.6 * self.filtered + 0.4 * e
        return getattr(self, f"_{self.phase}")(obs, state)

    # -- phases -------------------------------------------------------------------------------------
    def _approach(self, obs, state):
        c = self.cfg
        if obs[OBS_POSE_ERROR][_VALID] < 0.5 or self.filtered is None:
            self.status = SkillStatus(failed=True, reason="no_load")
            return motion.action(self.env_cfg)
        dx, dy, dyaw = self.filtered[_DX], self.filtered[_DY], self.filtered[_DYAW]
        lift = 0.0
        if state[_H] < c.carry_height - 0.01:
            lift = self.env_cfg.h_dot_max
        remaining = -dx
        if remaining <= c.stop_tol_m:
            self._to("check")
            return motion.action(self.env_cfg, h_dot=lift, clamp=1.0)
        # Axle offset from the slot axis: the load sits LOAD_AHEAD_OF_AXLE ahead of the axle.
        axle_dy = dy - LOAD_AHEAD_OF_AXLE * math.sin(dyaw)
        heading_cmd = -math.atan(c.k_lateral * axle_dy)
        omega = c.k_heading * (heading_cmd - dyaw)
        v = max(c.final_speed, min(c.speed, 0.6 * remaining))
        return motion.action(self.env_cfg, v=v, omega=max(-0.3, min(0.3, omega)), h_dot=lift, clamp=1.0)

    def _check(self, obs, state):
        if abs(float(state[_V])) > 0.02 or self.phase_t < 0.5:
            return motion.action(self.env_cfg, clamp=1.0)
        assert self.filtered is not None
        dx, dy, dyaw = self.filtered[_DX], self.filtered[_DY], self.filtered[_DYAW]
        c = self.cfg
        if abs(dy) > c.align_tol_m or abs(dyaw) > math.radians(c.align_tol_deg) or abs(dx) > 3 * c.stop_tol_m + 0.02:
            return self._retry()
        self._to("lower")
        return motion.action(self.env_cfg, clamp=1.0)

    def _retry(self):
        self.retries += 1
        if self.retries > self.cfg.max_retries:
            self.status = SkillStatus(failed=True, reason="misaligned")
            return motion.action(self.env_cfg)
        self._to("backoff")
        return motion.action(self.env_cfg, clamp=1.0)

    def _backoff(self, obs, state):
        lift = self.env_cfg.h_dot_max if state[_H] < self.cfg.carry_height - 0.01 else 0.0
        if lift > 0 and self.phase_t < 3.0:
            return motion.action(self.env_cfg, h_dot=lift, clamp=1.0)  # lift clear before moving
        if self.travel < -self.cfg.retry_backoff:
            self._to("approach")
            return motion.action(self.env_cfg, clamp=1.0)
        assert self.filtered is not None
        # Reverse while already steering out the heading error.
        omega = -0.8 * self.filtered[_DYAW]
        return motion.action(self.env_cfg, v=-0.3, omega=omega, h_dot=lift, clamp=1.0)

    def _lower(self, obs, state):
        if state[_H] > 0.012 and self.phase_t < 4.0:
            return motion.action(self.env_cfg, h_dot=-self.env_cfg.h_dot_max, clamp=1.0)
        if self.phase_t < 1.0:
            return motion.action(self.env_cfg, h_dot=-0.05, clamp=1.0)
        assert self.filtered is not None
        dx, dy, dyaw = self.filtered[_DX], self.filtered[_DY], self.filtered[_DYAW]
        c = self.cfg
        if math.hypot(dx, dy) > c.settle_tol_m or abs(dyaw) > math.radians(c.settle_tol_deg):
            self._to("relift")  # take the load up again; the planner decides what next
            return motion.action(self.env_cfg, clamp=1.0)
        self._to("release")
        return motion.action(self.env_cfg, clamp=-1.0)

    def _relift(self, obs, state):
        if state[_H] >= self.cfg.carry_height - 0.01 or self.phase_t > 3.0:
            self.status = SkillStatus(failed=True, reason="misaligned_after_lowering")
            return motion.action(self.env_cfg, clamp=1.0)
        return motion.action(self.env_cfg, h_dot=self.env_cfg.h_dot_max, clamp=1.0)

    def _release(self, obs, state):
        if state[_CLAMP] > 0.5:
            return motion.action(self.env_cfg, clamp=-1.0)
        self._to("retreat")
        return motion.action(self.env_cfg, clamp=-1.0)

    def _retreat(self, obs, state):
        if self.travel < -self.cfg.retreat:
            self.status = SkillStatus(done=True)
            return motion.action(self.env_cfg)
        return motion.action(self.env_cfg, v=-0.3, h_dot=-0.02, clamp=-1.0)
