"""Rule-based picking: perception of the pallet, and a controller on the picking record.

Perception (run by the pipeline, ``planner.pipeline.PickPipeline``): the camera finds the bale and
gives its bearing (OpenCV colour segmentation); the LiDAR returns in that bearing window give the
face line of the bale, hence the pallet's position and heading. The true pose of the cargo is never
read. The pipeline averages these measurements into a tracked pallet pose on the map and hands the
controller the truck's pose relative to the seated pose (``observation.target``).

The controller (``pick_decision``) is a function of one record: search while the pallet is not
measured; otherwise drive the drive axle onto the pallet's axis (short of the standoff), turn onto
the axis on the spot, insert while steering onto it, latch the clamp when the face is reached
(creeping until the load is seated), then lift to the carry height. Which of these it does (the
manoeuvre) is the picker's own decision (``next_mode``, with hysteresis on the previous step's
manoeuvre, which the record carries as ``observation.previous_manoeuvre``); ``pick_decision``
returns it with the action, and a learner predicts both.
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
from hmer_data.keys import OBS_PREV_MANOEUVRE, OBS_STATE, OBS_TARGET, PICK_MANOEUVRES, STATE_NAMES, TARGET_NAMES, index
from hmer_data.planner import motion
from hmer_data.planner.status import SkillStatus

_H = index(STATE_NAMES, "fork_height")
_CLAMP = index(STATE_NAMES, "clamp")
_LOAD = index(STATE_NAMES, "load_kg")
_ALONG, _LAT, _DYAW, _FACE, _VALID = (index(TARGET_NAMES, n) for n in TARGET_NAMES)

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
    """Tuning of the rule-based picker (perception and controller)."""

    search_rate: float = 0.35  # [rad/s] turning while the pallet is not measured
    window_deg: float = 30.0  # LiDAR bearing window around the camera bearing
    max_range: float = 5.0
    track_until_face_m: float = 0.6  # measurements stop when the face is this close (tines entering)
    view_tol_deg: float = 25.0  # a fit is kept only if the face was seen within this of head-on...
    gate_m: float = 0.25  # ...and, once the track has three, within these of the track
    gate_deg: float = 5.0
    standoff: float = 1.3  # pre-insertion base pose: this far short of the seated pose [m]
    aim_ahead_m: float = 0.5  # off the axis: aim at the axis this far ahead of the axle
    reverse_beyond_m: float = 0.1  # back up when the axle is this far past the standoff
    heading_tol_deg: float = 15.0  # driving to the standoff point: the speed fades to 0 at this heading error
    insert_tol_m: float = 0.03  # start inserting with the axle this close to the axis...
    insert_tol_deg: float = 1.5  # ...and the heading this close to it
    turn_band_m: float = 0.05  # a turn onto the axis goes on while the axle stays this close to it
    inserted_tol_m: float = 0.08  # keep inserting within these once the tines are in the pockets
    inserted_tol_deg: float = 4.0
    tines_in_m: float = 0.35  # past the standoff by this much, the tines are in the pockets
    approach_speed: float = 0.4
    insert_speed: float = 0.25
    seat_margin: float = 0.015  # stop when the face is this close to the seated position [m]
    creep_speed: float = 0.05  # [m/s] pushing in while the clamp waits for a seated load
    lift_height: float = 0.15


PICK = PickConfig()
FACE_AT_SEAT = SEATED_BASE_OFFSET - L.BALE_HALF[0] - L.LIDAR_POS[0]  # LiDAR-to-face range when seated


def pick_status(rec: dict[str, np.ndarray], c: PickConfig = PICK) -> SkillStatus:
    """Done when the clamped load is lifted to the carry height; failed if it did not come up."""
    s = rec[OBS_STATE]
    if s[_CLAMP] > 0.5 and s[_H] >= c.lift_height - 0.01:
        return SkillStatus(done=True) if s[_LOAD] > 50.0 else SkillStatus(failed=True, reason="load_not_lifted")
    return SkillStatus()


def _insertion_remaining(t: np.ndarray, max_range: float) -> float:
    remaining = -t[_ALONG]
    if t[_FACE] < max_range - 1e-3:
        remaining = min(remaining, t[_FACE] - FACE_AT_SEAT)
    return remaining


SEARCH, APPROACH, BACK_UP, TURN, INSERT, SEAT, LIFT = range(len(PICK_MANOEUVRES))


def _geometry(t: np.ndarray, c: PickConfig) -> tuple[float, float, bool, float]:
    """The drive axle's offset from the axis, along it (pallet frame), whether the tines are in, the standoff."""
    along, lateral, dyaw = t[_ALONG], t[_LAT], t[_DYAW]
    axle_lat = lateral + L.DRIVE_AXLE_X * math.sin(dyaw)  # turning on the spot keeps the axle in place
    axle_along = along + L.DRIVE_AXLE_X * math.cos(dyaw)  # pallet frame, as the seated base's "along"
    return axle_lat, axle_along, along > -c.standoff + c.tines_in_m, -c.standoff + L.DRIVE_AXLE_X


def next_mode(prev: int, rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: PickConfig = PICK) -> int:
    """The manoeuvre for this record, given the previous one (the demonstrator's decision).

    Each switch has hysteresis: insertion, once started, goes on within the wider inserted
    tolerances; backing up goes on until the standoff is reached; a turn onto the axis goes on while
    the axle stays within a wider band of it and heading is left to turn. Within a manoeuvre the picker's law is continuous.
    """
    s = rec[OBS_STATE].astype(np.float64)
    t = rec[OBS_TARGET].astype(np.float64)
    if s[_CLAMP] > 0.5:
        return LIFT
    if t[_VALID] < 0.5:
        return SEARCH
    axle_lat, axle_along, tines_in, standoff_axle = _geometry(t, c)
    dyaw = abs(t[_DYAW])
    inserting = prev in (INSERT, SEAT) or tines_in
    tol_m, tol_deg = (c.inserted_tol_m, c.inserted_tol_deg) if inserting else (c.insert_tol_m, c.insert_tol_deg)
    if abs(axle_lat) < tol_m and dyaw < math.radians(tol_deg):
        seated = prev == SEAT or _insertion_remaining(t, env_cfg.lidar_max_range) <= c.seat_margin
        return SEAT if seated else INSERT
    # A turn goes on within the wider band while there is heading left to turn; once aligned off the
    # insertion tolerance it is over (else aligned at 3-5 cm off the axis it would turn by nothing, forever).
    turning = prev == TURN and dyaw >= math.radians(c.insert_tol_deg)
    turn_band = c.turn_band_m if turning else c.insert_tol_m
    if abs(axle_lat) < turn_band and not tines_in:  # the axle is on the axis: turning on the spot keeps it there
        return TURN
    past = axle_along - standoff_axle
    if past > c.reverse_beyond_m or (prev == BACK_UP and past > 0.0):
        return BACK_UP
    return APPROACH


def previous_of(rec: dict[str, np.ndarray]) -> int:
    """The previous step's manoeuvre, as the record carries it."""
    return int(np.argmax(rec[OBS_PREV_MANOEUVRE]))


def pick_decision(rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: PickConfig = PICK) -> tuple[np.ndarray, int]:
    """The rule-based picker's decision on one record: its manoeuvre, and that manoeuvre's action."""
    mode = next_mode(previous_of(rec), rec, env_cfg, c)
    return pick_law(mode, rec, env_cfg, c), mode


def pick_law(mode: int, rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: PickConfig = PICK) -> np.ndarray:
    """The action of manoeuvre ``mode`` on one record (the clamp as a level: +1 closed, -1 open)."""
    s = rec[OBS_STATE].astype(np.float64)
    t = rec[OBS_TARGET].astype(np.float64)
    if mode == LIFT:  # latched: lift to the carry height, then hold
        lift = env_cfg.h_dot_max if s[_H] < c.lift_height - 0.01 else 0.0
        return motion.action(env_cfg, h_dot=lift, clamp=1.0)
    if mode == SEARCH:
        return motion.action(env_cfg, omega=c.search_rate, clamp=-1.0)
    lateral, dyaw = t[_LAT], t[_DYAW]
    if mode == SEAT:
        return motion.action(env_cfg, v=c.creep_speed, clamp=1.0)  # the env latches once seated
    if mode == INSERT:  # steering onto the axis
        remaining = _insertion_remaining(t, env_cfg.lidar_max_range)
        v = min(c.insert_speed, 0.05 + max(0.0, remaining))
        omega = -1.2 * dyaw - 1.5 * lateral
        return motion.action(env_cfg, v=v, omega=max(-0.15, min(0.15, omega)), clamp=-1.0)
    if mode == TURN:
        return motion.action(env_cfg, omega=motion.turn_rate(-dyaw, 1.5, 0.5, minimum=0.03), clamp=-1.0)
    # Off the axis (or misaligned with the tines in): pursue the axis, aiming at a point on it ahead
    # of the axle; back up to the standoff when too close to the pallet to converge.
    axle_lat, axle_along, _, standoff_axle = _geometry(t, c)
    reverse = mode == BACK_UP
    aim = standoff_axle if reverse else axle_along + c.aim_ahead_m
    ex, ey = aim - axle_along, -axle_lat
    cy, sy = math.cos(dyaw), math.sin(dyaw)
    lx, ly = cy * ex + sy * ey, -sy * ex + cy * ey  # the pallet frame rotated into the truck's
    heading_err = math.atan2(ly, lx) if not reverse else math.atan2(-ly, -lx)
    # Speed fades out with the heading error (turning on the spot beyond heading_tol_deg), so that
    # driving and turning blend instead of switching at a threshold a learner would have to time.
    dist = math.hypot(lx, ly)
    fade = max(0.0, 1.0 - abs(heading_err) / math.radians(c.heading_tol_deg))
    v = min(c.approach_speed, 0.1 + 0.8 * dist) * fade * (-1.0 if reverse else 1.0)
    return motion.action(env_cfg, v=v, omega=motion.turn_rate(heading_err, 1.5, 0.5), clamp=-1.0)


class PalletTracker:
    """The pipeline's perception of the pallet: camera bearing + LiDAR face fit, averaged on the map."""

    def __init__(self, env_cfg: EnvConfig, c: PickConfig = PICK):
        self.env_cfg, self.cfg = env_cfg, c
        self.reset()

    def reset(self) -> None:
        self.estimates: list[Pose2D] = []
        self.disagreeing: list[Pose2D] = []  # consecutive fits that disagree with the track

    @property
    def pallet(self) -> Pose2D | None:
        if not self.estimates:
            return None
        a = np.asarray(self.estimates)
        yaw = math.atan2(np.sin(a[:, 2]).mean(), np.cos(a[:, 2]).mean())
        return float(a[:, 0].mean()), float(a[:, 1].mean()), yaw

    def measure(self, ranges: np.ndarray, pose: Pose2D, bearing: float) -> Pose2D | None:
        """Pallet pose on the map from the LiDAR returns around ``bearing`` (from the camera axis)."""
        pts = motion.lidar_points_body(ranges, self.env_cfg.lidar_max_range)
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

    def _agree(self, a: Pose2D, b: Pose2D) -> bool:
        return math.dist(a[:2], b[:2]) < self.cfg.gate_m and abs(wrap_angle(a[2] - b[2])) < math.radians(self.cfg.gate_deg)

    def _add(self, est: Pose2D, pose: Pose2D) -> None:
        """Average a fit into the track, or, after three that agree with each other but not with it, restart it.

        A face seen at a slant is often a side face: only fits seen nearly head-on count. Fits that
        consistently disagree with the track mean the pallet has moved (a push, a knock).
        """
        if abs(wrap_angle(est[2] - pose[2])) > math.radians(self.cfg.view_tol_deg):
            return
        pallet = self.pallet
        if pallet is None or len(self.estimates) < 3 or self._agree(est, pallet):
            self.estimates.append(est)
            self.disagreeing = []
            return
        if self.disagreeing and not self._agree(est, self.disagreeing[-1]):
            self.disagreeing = []
        self.disagreeing.append(est)
        if len(self.disagreeing) >= 3:
            self.estimates, self.disagreeing = self.disagreeing, []

    def face_distance(self, ranges: np.ndarray) -> float:
        """Range from the LiDAR to the face straight ahead (median of the central beams), or max range."""
        central = np.concatenate([ranges[-3:], ranges[:4]])
        if (central >= self.env_cfg.lidar_max_range - 1e-3).any():
            return float(self.env_cfg.lidar_max_range)
        return float(np.median(central))

    def update(self, image: np.ndarray | None, ranges: np.ndarray, pose: Pose2D, loaded: bool = False) -> np.ndarray:
        """One step of perception; returns ``observation.target`` (float64, ``TARGET_NAMES``).

        Nothing is measured while the forks hold the load (``loaded``): the LiDAR then sees past it.
        """
        face = self.face_distance(ranges)
        if face > self.cfg.track_until_face_m and not loaded:
            bearing = None
            if image is not None and image.any():
                bearing = bale_bearing(image)
            if bearing is None and self.estimates:  # camera off: look where the pallet is
                px, py, _ = self.pallet  # type: ignore[misc]
                bx, by = to_frame(pose, px, py)
                bearing = math.atan2(by, bx - CAM_X)
            if bearing is not None:
                est = self.measure(ranges, pose, bearing)
                if est is not None:
                    self._add(est, pose)
        out = np.zeros(len(TARGET_NAMES))
        pallet = self.pallet
        if pallet is None:
            return out
        px, py, psi = pallet
        seated = (px - SEATED_BASE_OFFSET * math.cos(psi), py - SEATED_BASE_OFFSET * math.sin(psi), psi)
        out[_ALONG], out[_LAT] = to_frame(seated, *pose[:2])
        out[_DYAW] = wrap_angle(pose[2] - psi)
        out[_FACE] = face
        out[_VALID] = 1.0
        return out
