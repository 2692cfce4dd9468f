"""Rule-based picking: find the load in the fork camera, fit its face in the LiDAR, insert, lift.

The camera finds the bale and gives its bearing (OpenCV colour segmentation); the LiDAR returns in
that bearing window give the face line of the bale, hence the pallet's position and heading. The
true pose of the cargo is never read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hmer_data.envs import layout as L
from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.geometry import to_frame, wrap_angle
from hmer_data.envs.layout import Pose2D
from hmer_data.keys import LOCALISATION_POSE, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_STATE, STATE_NAMES, Expert, index
from hmer_data.planner import motion
from hmer_data.planner.skill import PipelineSkill, SkillStatus

_V = index(STATE_NAMES, "v")
_H = index(STATE_NAMES, "fork_height")
_CLAMP = index(STATE_NAMES, "clamp")
_LOAD = index(STATE_NAMES, "load_kg")

SEATED_BASE_OFFSET = L.CARRIAGE_X + L.SEAT_IN_CARRIAGE[0]  # pallet centre ahead of the base when seated
BALE_FACE_OFFSET = L.PALLET_HALF[0] - L.BALE_HALF[0]  # the bale face sits this far behind the pallet face
CAM_X = L.CARRIAGE_X + 0.10
FOCAL_PX = 42.0 / math.tan(math.radians(35.0))  # 84 px wide, 70 degree field of view


def bale_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of the cream-coloured bale (uint8 mask)."""
    im = image.astype(np.int16)
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    m = (r > 185) & (g > 175) & (b > 140) & (b < 225) & (r - b > 12) & (r - b < 60)
    return m.astype(np.uint8)


def bale_bearing(image: np.ndarray, min_pixels: int = 12) -> float | None:
    """Bearing of the bale's centroid from the camera axis [rad, CCW], or None if not seen."""
    mask = bale_mask(image)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_pixels:
        return None
    u = centroids[k][0]
    return math.atan2((image.shape[1] / 2.0 - u), FOCAL_PX)


def fit_face(points_world: np.ndarray, heading: float) -> Pose2D | None:
    """Pallet pose from LiDAR returns on the bale, seen roughly along ``heading``.

    Starting from the viewing heading as the pallet axis, the returns nearest along the axis are
    the bale's front face; a robust line fit through them gives the face direction, whose normal
    is the new axis (three rounds). The face's mid-point, moved back half the bale depth, is the
    pallet centre. Returns from a visible side face lie deeper along the axis and drop out.
    """
    if len(points_world) < 6:
        return None
    psi = heading
    front = np.zeros(len(points_world), dtype=bool)
    for _ in range(3):
        axis = np.array([math.cos(psi), math.sin(psi)])
        u = points_world @ axis
        front = u < float(np.percentile(u, 5)) + 0.08
        if front.sum() < 4:
            return None
        vx, vy, _, _ = cv2.fitLine(points_world[front].astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        normal = math.atan2(vx, -vy)  # the face direction turned by -90 degrees
        psi = min((normal, normal + math.pi), key=lambda a: abs(wrap_angle(a - psi)))
    axis = np.array([math.cos(psi), math.sin(psi)])
    perp = np.array([-axis[1], axis[0]])
    pf = points_world[front]
    u_face = float(np.median(pf @ axis))
    w = pf @ perp
    w_mid = 0.5 * (float(w.min()) + float(w.max()))
    centre = (u_face + L.BALE_HALF[0]) * axis + w_mid * perp
    return float(centre[0]), float(centre[1]), wrap_angle(psi)


@dataclass(frozen=True)
class PickConfig:
    """Tuning of the rule-based picker."""

    search_rate: float = 0.35  # [rad/s] turning while the bale is not in view
    window_deg: float = 30.0  # LiDAR bearing window around the camera bearing
    max_range: float = 5.0
    standoff: float = 1.3  # pre-insertion base pose: this far short of the seated pose [m]
    align_tol_m: float = 0.03
    align_tol_deg: float = 1.5
    max_aligns: int = 4
    approach_speed: float = 0.4
    insert_speed: float = 0.25
    seat_margin: float = 0.015  # stop when the face is this close to the seated position [m]
    lift_height: float = 0.15
    stall_s: float = 1.5
    moved_tol_m: float = 0.05  # during insertion: the pallet moved, start over
    moved_tol_deg: float = 3.0
    give_up_s: float = 60.0


class RulePicker(PipelineSkill):
    """Search -> measure -> align -> insert -> clamp -> lift.

    Still a state machine over its own measurements (a stored pallet estimate, phase timers,
    attempt counters), unlike the navigator and the placer, so it has no ``demonstrator_action``.
    """

    def __init__(self, env_cfg: EnvConfig, cfg: PickConfig | None = None):
        self.cfg = cfg or PickConfig()
        super().__init__(Expert.PICK, env_cfg, self.cfg.give_up_s)

    def reset(self, goal: Pose2D | None) -> None:
        super().reset(goal)
        self.phase = "search"
        self.searched = 0.0
        self.aligns = 0
        self.stalled = 0.0
        self.clamp_tries = 0
        self.phase_t = 0.0
        self.estimates: list[Pose2D] = []
        self.pallet: Pose2D | None = None
        self.target: Pose2D | None = None
        self.recent: list[Pose2D] = []

    def _to(self, phase: str) -> None:
        self.phase, self.phase_t = phase, 0.0

    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, SkillStatus]:
        self.phase_t += self.dt
        pose: Pose2D = tuple(float(v) for v in record[LOCALISATION_POSE])  # type: ignore[assignment]
        handler = getattr(self, f"_{self.phase}")
        action = handler(record, pose, record[OBS_STATE])
        # The clamp as a level (+1 closed, -1 open), as the policies learn it: "keep" is whichever
        # the clamp already is.
        keep_closed = action[3] > 0.5 or (action[3] > -0.5 and record[OBS_STATE][_CLAMP] > 0.5)
        action[3] = 1.0 if keep_closed else -1.0
        return action, self.status

    # -- phases ---------------------------------------------------------------------------------------
    def _search(self, obs, pose, state):
        image = obs.get(OBS_IMAGE_FRONT)
        if image is None or not image.any():
            return motion.action(self.env_cfg)  # camera frame not rendered yet
        bearing = bale_bearing(image)
        if bearing is None:
            self.searched += self.cfg.search_rate * self.dt
            if self.searched > 2 * math.pi:
                self.status = SkillStatus(failed=True, reason="pallet_not_found")
            return motion.action(self.env_cfg, omega=self.cfg.search_rate)
        est = self._measure(obs, pose, bearing)
        if est is None:
            return motion.action(self.env_cfg, omega=motion.turn_rate(bearing, 1.0, 0.3))
        self.estimates.append(est)
        if len(self.estimates) >= 3:
            self.pallet = self._average(self.estimates[-3:])
            self._plan_align()
            self._to("turn_to_target")
        return motion.action(self.env_cfg)

    def _measure(self, obs, pose, bearing: float) -> Pose2D | None:
        pts = motion.lidar_points_body(obs[OBS_LIDAR], self.env_cfg.lidar_max_range)
        if len(pts) == 0:
            return None
        rel = pts - np.array([CAM_X, 0.0])
        ang = np.arctan2(rel[:, 1], rel[:, 0])
        rng = np.hypot(rel[:, 0], rel[:, 1])
        off = np.mod(ang - bearing + math.pi, 2 * math.pi) - math.pi  # wrapped to [-pi, pi)
        sel = (np.abs(off) < math.radians(self.cfg.window_deg)) & (rng < self.cfg.max_range)
        if sel.sum() < 6:
            return None
        near = pts[sel]
        # Keep the cluster around the nearest returns (the bale), not the wall behind it.
        d = np.hypot(near[:, 0], near[:, 1])
        near = near[d < d.min() + 1.6]
        return fit_face(motion.body_to_world(pose, near), pose[2])

    @staticmethod
    def _average(ests: list[Pose2D]) -> Pose2D:
        a = np.asarray(ests)
        yaw = math.atan2(np.sin(a[:, 2]).mean(), np.cos(a[:, 2]).mean())
        return float(a[:, 0].mean()), float(a[:, 1].mean()), yaw

    def _plan_align(self) -> None:
        assert self.pallet is not None
        px, py, psi = self.pallet
        back = SEATED_BASE_OFFSET + self.cfg.standoff
        self.target = (px - back * math.cos(psi), py - back * math.sin(psi), psi)

    def _target_axle(self):
        assert self.target is not None
        return motion.axle_of(self.target)

    def _turn_to_target(self, obs, pose, state):
        ax, ay = motion.axle_of(pose)
        tx, ty = self._target_axle()
        if math.hypot(tx - ax, ty - ay) < 0.04:
            self._to("turn_to_axis")
            return motion.action(self.env_cfg)
        heading = math.atan2(ty - ay, tx - ax)
        # Drive backwards when the target lies behind: it needs less turning.
        self.reverse = abs(wrap_angle(heading - pose[2])) > math.pi / 2
        if self.reverse:
            heading = wrap_angle(heading + math.pi)
        err = wrap_angle(heading - pose[2])
        if abs(err) < math.radians(1.0) and abs(state[_V]) < 0.05:
            self._to("drive_to_target")
        return motion.action(self.env_cfg, omega=motion.turn_rate(err, 1.5, 0.5))

    def _drive_to_target(self, obs, pose, state):
        ax, ay = motion.axle_of(pose)
        tx, ty = self._target_axle()
        lx, ly = to_frame((ax, ay, pose[2]), tx, ty)
        if (lx <= 0.01 and not self.reverse) or (lx >= -0.01 and self.reverse) or math.hypot(lx, ly) < 0.02:
            self._to("turn_to_axis")
            return motion.action(self.env_cfg)
        v = math.copysign(min(self.cfg.approach_speed, 0.1 + 0.8 * abs(lx)), lx)
        heading_err = math.atan2(ly, abs(lx)) * (1 if lx > 0 else -1)
        return motion.action(self.env_cfg, v=v, omega=motion.turn_rate(heading_err, 1.0, 0.3, minimum=0.0))

    def _turn_to_axis(self, obs, pose, state):
        assert self.target is not None
        err = wrap_angle(self.target[2] - pose[2])
        if abs(err) < math.radians(0.5) and abs(state[_V]) < 0.03:
            self.estimates = []
            self._to("verify")
        return motion.action(self.env_cfg, omega=motion.turn_rate(err, 1.5, 0.5, minimum=0.03))

    def _verify(self, obs, pose, state):
        est = self._measure(obs, pose, 0.0)
        if est is not None:
            self.estimates.append(est)
        if len(self.estimates) < 3:
            if self.phase_t > 2.0:
                self.status = SkillStatus(failed=True, reason="pallet_lost")
            return motion.action(self.env_cfg)
        self.pallet = self._average(self.estimates)
        self._plan_align()
        assert self.target is not None
        ex, ey = to_frame(self.target, *pose[:2])
        yaw_err = wrap_angle(self.target[2] - pose[2])
        if abs(ey) < self.cfg.align_tol_m and abs(yaw_err) < math.radians(self.cfg.align_tol_deg):
            self._to("insert")
        else:
            self.aligns += 1
            if self.aligns > self.cfg.max_aligns:
                self.status = SkillStatus(failed=True, reason="cannot_align")
            self.estimates = []
            self._to("turn_to_target")
        return motion.action(self.env_cfg)

    def _insert(self, obs, pose, state):
        assert self.pallet is not None
        px, py, psi = self.pallet
        # Base position along the pallet axis relative to the seated pose, and lateral offset.
        seated = (px - SEATED_BASE_OFFSET * math.cos(psi), py - SEATED_BASE_OFFSET * math.sin(psi), psi)
        along, lateral = to_frame(seated, *pose[:2])
        yaw_err = wrap_angle(pose[2] - psi)
        face = self._face_distance(obs)
        if face is not None and face > 0.6 and self._pallet_moved(obs, pose):
            self.status = SkillStatus(failed=True, reason="pallet_moved")
            return motion.action(self.env_cfg)
        remaining = -along if face is None else min(-along, face - (SEATED_BASE_OFFSET - L.BALE_HALF[0] - L.LIDAR_POS[0]))
        if remaining <= self.cfg.seat_margin:
            self._to("clamp")
            return motion.action(self.env_cfg)
        v = min(self.cfg.insert_speed, 0.05 + remaining)
        if abs(state[_V]) < 0.02 and self.phase_t > 1.0:
            self.stalled += self.dt
            if self.stalled > self.cfg.stall_s:
                self.status = SkillStatus(failed=True, reason="insertion_jammed")
        else:
            self.stalled = 0.0
        omega = -1.2 * yaw_err - 1.5 * lateral * (1.0 if v > 0 else 0.0)
        return motion.action(self.env_cfg, v=v, omega=max(-0.15, min(0.15, omega)))

    def _pallet_moved(self, obs, pose) -> bool:
        """Whether the pallet moved since it was measured (averaged over the last three scans)."""
        assert self.pallet is not None
        est = self._measure(obs, pose, 0.0)
        if est is None:
            return False
        self.recent = (self.recent + [est])[-3:]
        if len(self.recent) < 3:
            return False
        x, y, yaw = self._average(self.recent)
        px, py, pyaw = self.pallet
        return math.hypot(x - px, y - py) > self.cfg.moved_tol_m or abs(wrap_angle(yaw - pyaw)) > math.radians(self.cfg.moved_tol_deg)

    def _face_distance(self, obs) -> float | None:
        """Distance from the LiDAR to the bale face straight ahead (median of the central beams)."""
        r = obs[OBS_LIDAR]
        central = np.concatenate([r[-3:], r[:4]])
        if (central >= self.env_cfg.lidar_max_range - 1e-3).any():
            return None
        return float(np.median(central))

    def _clamp(self, obs, pose, state):
        if state[_CLAMP] > 0.5:
            self._to("lift")
            return motion.action(self.env_cfg, clamp=1.0)
        if self.phase_t > 0.5:
            # Not latched: the load is not seated yet. Creep in a little and try again.
            self.clamp_tries += 1
            if self.clamp_tries > 4:
                self.status = SkillStatus(failed=True, reason="not_seated")
                return motion.action(self.env_cfg)
            self._to("creep")
        return motion.action(self.env_cfg, clamp=1.0)

    def _creep(self, obs, pose, state):
        if self.phase_t > 0.3:
            self._to("clamp")
            return motion.action(self.env_cfg, clamp=1.0)
        return motion.action(self.env_cfg, v=0.1, clamp=1.0)

    def _lift(self, obs, pose, state):
        if state[_H] >= self.cfg.lift_height - 0.01:
            if state[_LOAD] > 50.0:
                self.status = SkillStatus(done=True)
            elif self.phase_t > 2.0:
                self.status = SkillStatus(failed=True, reason="load_not_lifted")
            return motion.action(self.env_cfg, clamp=1.0)
        return motion.action(self.env_cfg, h_dot=self.env_cfg.h_dot_max, clamp=1.0)
