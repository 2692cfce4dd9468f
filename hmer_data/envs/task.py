"""The task's ground truth: predicates, the canonical stage, targets, per-expert rewards, metrics.

Everything here is derived from physics; nothing knows which expert is acting.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from hmer_data.envs import layout as L
from hmer_data.envs.geometry import quat_angle, rect_circle_gaps, rpy_of_mat, to_frame, wrap_angle
from hmer_data.envs.physics import ForkliftPhysics
from hmer_data.keys import Expert, FailureReason, Stage

# Insertion depth of the tines into the pallet [m] when the pallet face touches the backrest.
FULL_DEPTH = L.TINE_LENGTH
_TINE_TIP_X = L.BACKREST_FACE_X + L.TINE_LENGTH  # in the carriage frame
_FORK_FOOTPRINT_X = (L.CARRIAGE_X, L.CARRIAGE_X + _TINE_TIP_X)
_FORK_HALF_WIDTH = L.TINE_Y + L.TINE_HALF_WIDTH


@dataclass(frozen=True)
class Tolerances:
    """Frozen v0 tolerances."""

    slot_pos_m: float = 0.10  # success: load within this of the slot centre (planar)
    slot_yaw_deg: float = 5.0  # success: and within this of the slot heading
    level_deg: float = 5.0  # success: and resting level
    tipped_deg: float = 30.0  # abort: the pallet tilted this far
    in_slot_m: float = 0.35  # the load counts as "in the slot region" within this box
    insert_min_depth: float = 0.30  # forks count as inserted past this depth
    seated_depth: float = 1.00  # and as seated past this one
    insert_lateral_m: float = 0.10  # lateral offset the pockets admit
    insert_yaw_deg: float = 10.0
    seated_yaw_deg: float = 5.0
    forks_clear_m: float = 0.05  # tine tips this far outside the pallet footprint


@dataclass(frozen=True)
class RewardConfig:
    """Coefficients of the three experts' reward terms (see the env docstring for formulas)."""

    nav_progress: float = 1.0
    nav_time: float = -0.01
    nav_smoothness: float = -0.05
    collision: float = -10.0
    pick_position: float = -0.1
    pick_orientation: float = -0.1
    pick_lift: float = 1.0
    place_lambda: float = 0.01
    place_eps: float = 0.01
    place_angle_weight: float = 0.5  # metres of error per radian in d_target
    place_success: float = 10.0
    place_shaping: str = "reciprocal"  # or "potential": gamma * Phi(s') - Phi(s)
    pick_shaping: str = "error"
    """The picker's position and orientation terms: "error", the weighted errors each step (the
    paper's pose minimisation), or "potential", gamma * Phi(s') - Phi(s) with Phi those weighted
    errors. Under "error" every step costs, so an episode that ends early costs less: a collision
    (-10) paid more than finishing on 10.9% of the demonstrator's picking frames. Under "potential"
    a pick's return is how much its pose error fell, plus the lift and the collision: ending early
    saves nothing. Measured: it did not stop PPO on the picker's decisions from colliding more in
    the full task (static collisions while picking 3 -> 22 in 106,496 steps, docs/results.md)."""
    gamma: float = 0.99

    def __post_init__(self) -> None:
        if self.place_shaping not in ("reciprocal", "potential"):
            raise ValueError(f"place_shaping must be 'reciprocal' or 'potential', got {self.place_shaping!r}")
        if self.pick_shaping not in ("error", "potential"):
            raise ValueError(f"pick_shaping must be 'error' or 'potential', got {self.pick_shaping!r}")


def _shaped(gamma: float, phi: float, previous: float) -> float:
    """The potential-based term gamma Phi(s') - Phi(s); 0 on an episode's first step (no previous Phi)."""
    return gamma * phi - previous if math.isfinite(previous) else 0.0


@dataclass
class Predicates:
    """Semantic predicates over the current physics state."""

    tine_contact: bool
    load_on_floor: bool
    forks_inserted: bool
    load_seated: bool
    lifted: bool
    in_slot: bool
    forks_clear: bool
    clamp: bool
    collision_static: bool
    collision_obstacle: bool

    @property
    def collision(self) -> bool:
        return self.collision_static or self.collision_obstacle

    def to_dict(self) -> dict[str, bool]:
        return dict(self.__dict__)


@dataclass
class Targets:
    """The task's targets for one scenario (2D poses in the world frame)."""

    pick_approach: L.Pose2D
    slot_approach: L.Pose2D
    slot: L.Pose2D

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in asdict(self).items()}


@dataclass
class Tracker:
    """What the task remembers between steps (saved with handover states)."""

    stage: str = Stage.UNLOADED.value
    goal_name: str = "pick_approach"
    goal_distance: float = math.nan
    place_potential: float = math.nan
    pick_potential: list[float] = field(default_factory=lambda: [math.nan, math.nan])  # position, orientation
    prev_action: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    releases: list[list[float]] = field(default_factory=list)  # [cm, deg] per release into the slot
    drops: int = 0
    success_time: float = math.nan


class Task:
    """Computes predicates, stage, goal, rewards and metrics for the env."""

    def __init__(self, physics: ForkliftPhysics, layout: L.WarehouseLayout, tol: Tolerances, rewards: RewardConfig):
        self.ph = physics
        self.layout = layout
        self.tol = tol
        self.rw = rewards
        self.targets: Targets | None = None
        self.obstacle_radii = np.zeros(0)
        self.tracker = Tracker()
        self._rel = (np.zeros(3), np.eye(3))  # pallet in the carriage frame, refreshed by predicates()

    # -- geometry -----------------------------------------------------------------------------
    def insertion(self) -> tuple[float, float, float, float]:
        """(depth, lateral offset, yaw error, height offset) of the pallet relative to the forks.

        Depth is how far the tine tips reach past the pallet's entry face; the height offset is the
        pallet origin's height in the carriage frame (tines are inside the pockets for [-0.06, 0.01]).
        """
        p, r = self._rel = self.ph.pallet_in_carriage()
        yaw = math.atan2(r[1, 0], r[0, 0])
        depth = _TINE_TIP_X - (p[0] - L.PALLET_HALF[0])
        return float(depth), float(p[1]), float(yaw), float(p[2])

    def footprint_gap(self, centers: list[list[float]], radii: list[float], carrying: bool | None = None) -> list[float]:
        """Gap between circles and the forklift footprint (chassis, forks, carried load)."""
        x, y, yaw = self.ph.base_pose()
        rects = [(x, y, yaw, *L.CHASSIS_X, L.CHASSIS_HALF_WIDTH), (x, y, yaw, *_FORK_FOOTPRINT_X, _FORK_HALF_WIDTH)]
        if carrying if carrying is not None else self.tracker.stage == Stage.CARRYING.value:
            rects.append((*self.ph.pallet_pose2d(), -L.PALLET_HALF[0], L.PALLET_HALF[0], L.PALLET_HALF[1]))
        return rect_circle_gaps(rects, centers, radii)

    def slot_error(self) -> tuple[float, float]:
        """Planar distance [m] and absolute heading error [rad] of the load to the slot."""
        assert self.targets is not None
        x, y, yaw = self.ph.pallet_pose2d()
        sx, sy, syaw = self.targets.slot
        return math.hypot(x - sx, y - sy), abs(wrap_angle(yaw - syaw))

    def pose_error(self) -> np.ndarray:
        """True 6-DoF pose error of the load in the slot frame: dx, dy, dz, droll, dpitch, dyaw."""
        assert self.targets is not None
        sx, sy, syaw = self.targets.slot
        c, s = math.cos(syaw), math.sin(syaw)
        r_slot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = self.ph.pallet_pos()
        dp = r_slot.T @ (p - np.array([sx, sy, 0.0]))
        roll, pitch, yaw = rpy_of_mat(r_slot.T @ self.ph.pallet_mat())
        return np.array([dp[0], dp[1], dp[2], roll, pitch, yaw])

    # -- predicates and stage -----------------------------------------------------------------
    def predicates(self) -> Predicates:
        ph = self.ph
        clamp = ph.clamp_engaged()
        load_on_floor = tine_contact = False
        hit_static = hit_static_pallet = False
        if ph.data.ncon:
            g1, g2 = ph.contact_pairs()
            pal1, pal2 = ph.is_pallet_geom[g1], ph.is_pallet_geom[g2]
            floor1, floor2 = g1 == ph.geom_floor, g2 == ph.geom_floor
            load_on_floor = bool(np.any((pal1 & floor2) | (pal2 & floor1)))
            tine_contact = bool(np.any((pal1 & ph.is_tine_geom[g2]) | (pal2 & ph.is_tine_geom[g1])))
            st1, st2 = ph.is_static_geom[g1], ph.is_static_geom[g2]
            hit_static = bool(np.any((ph.is_vehicle_geom[g1] & st2) | (ph.is_vehicle_geom[g2] & st1)))
            hit_static_pallet = bool(np.any((pal1 & st2) | (pal2 & st1)))

        depth, lateral, yaw, height = self.insertion()
        t = self.tol
        inserted = (
            depth > t.insert_min_depth
            and abs(lateral) < t.insert_lateral_m
            and abs(yaw) < math.radians(t.insert_yaw_deg)
            and -0.06 <= height <= 0.01
        )
        seated = inserted and depth >= t.seated_depth and abs(yaw) < math.radians(t.seated_yaw_deg)
        lifted = inserted and not load_on_floor and (tine_contact or clamp)

        assert self.targets is not None
        px, py, pyaw = self.ph.pallet_pose2d()
        ex, ey = to_frame(self.targets.slot, px, py)
        in_slot = abs(ex) <= t.in_slot_m and abs(ey) <= t.in_slot_m

        # Tine tips outside the pallet footprint, expanded by the clearance (the carriage only
        # slides vertically, so its heading is the chassis heading).
        cx, cy, _ = ph.carriage_pos()
        byaw = ph.base_pose()[2]
        c, s = math.cos(byaw), math.sin(byaw)
        forks_clear = True
        for side in (L.TINE_Y, -L.TINE_Y):
            tx, ty = cx + c * _TINE_TIP_X - s * side, cy + s * _TINE_TIP_X + c * side
            lx, ly = to_frame((px, py, pyaw), tx, ty)
            if abs(lx) < L.PALLET_HALF[0] + t.forks_clear_m and abs(ly) < L.PALLET_HALF[1] + t.forks_clear_m:
                forks_clear = False

        collision_static = hit_static or (lifted and hit_static_pallet)
        collision_obstacle = False
        n = len(self.obstacle_radii)
        if n:
            gaps = self.footprint_gap(ph.obstacle_xy()[:n].tolist(), self.obstacle_radii.tolist(), carrying=lifted)
            collision_obstacle = min(gaps) < 0.0
        return Predicates(
            tine_contact, load_on_floor, inserted, seated, lifted, in_slot, forks_clear, clamp, collision_static, collision_obstacle
        )

    def stage_of(self, p: Predicates) -> Stage:
        if p.lifted:
            return Stage.CARRYING
        level = self.ph.pallet_tilt() < math.radians(self.tol.level_deg)
        if p.in_slot and p.load_on_floor and level:
            return Stage.RELEASED if (p.forks_clear and not p.clamp) else Stage.PLACED
        return Stage.UNLOADED

    def is_success(self, stage: Stage) -> bool:
        if stage != Stage.RELEASED:
            return False
        dist, yaw = self.slot_error()
        return dist <= self.tol.slot_pos_m and yaw <= math.radians(self.tol.slot_yaw_deg)

    # -- goal ---------------------------------------------------------------------------------
    def goal_name_for(self, stage: Stage) -> str:
        """Before loading the pick-zone approach pose; with the load on board or in the slot, the slot's."""
        return "pick_approach" if stage == Stage.UNLOADED else "slot_approach"

    def goal_pose(self, name: str) -> L.Pose2D:
        assert self.targets is not None
        return getattr(self.targets, name)

    def goal_vector(self, name: str, pose: tuple[float, float, float] | None = None) -> np.ndarray:
        """The goal in the body frame of ``pose`` (the true base pose by default).

        dx, dy, distance, bearing, sin and cos of the heading error.
        """
        gx, gy, gyaw = self.goal_pose(name)
        pose = self.ph.base_pose() if pose is None else pose
        dx, dy = to_frame(pose, gx, gy)
        dyaw = wrap_angle(gyaw - pose[2])
        return np.array([dx, dy, math.hypot(dx, dy), math.atan2(dy, dx), math.sin(dyaw), math.cos(dyaw)], dtype=np.float32)

    # -- rewards --------------------------------------------------------------------------------
    def place_distance(self) -> float:
        dist, yaw = self.slot_error()
        return dist + self.rw.place_angle_weight * yaw

    def reward_terms(self, p: Predicates, stage: Stage, action: np.ndarray, success: bool) -> dict[str, dict[str, float]]:
        """Every expert's reward terms for this step. Each expert's reward is the sum of its terms."""
        rw, tr = self.rw, self.tracker
        collision = rw.collision if p.collision else 0.0

        goal = self.goal_name_for(stage)
        gx, gy, _ = self.goal_pose(goal)
        bx, by, _ = self.ph.base_pose()
        dist = math.hypot(gx - bx, gy - by)
        same_goal = goal == tr.goal_name and math.isfinite(tr.goal_distance)
        progress = rw.nav_progress * (tr.goal_distance - dist) if same_goal else 0.0
        da = np.asarray(action[:2], dtype=np.float64) - np.asarray(tr.prev_action[:2])
        nav = {
            "progress": progress,
            "time": rw.nav_time,
            "smoothness": rw.nav_smoothness * float(da @ da),
            "collision": collision,
        }

        p_local, _ = self._rel  # from this step's predicates
        sx, sy, sz = L.SEAT_IN_CARRIAGE
        e_pos = math.sqrt((p_local[0] - sx) ** 2 + (p_local[1] - sy) ** 2 + (p_local[2] - sz) ** 2)
        e_ang = quat_angle(self.ph.carriage_quat(), self.ph.pallet_quat())
        pick_phi = [rw.pick_position * e_pos, rw.pick_orientation * e_ang]
        if rw.pick_shaping == "error":
            position, orientation = pick_phi
        else:
            position, orientation = (_shaped(rw.gamma, now, was) for now, was in zip(pick_phi, tr.pick_potential, strict=True))
        pick = {
            "position": position,
            "orientation": orientation,
            "lift": rw.pick_lift if (p.lifted and p.clamp) else 0.0,
            "collision": collision,
        }

        d = self.place_distance()
        phi = rw.place_lambda / (d + rw.place_eps)
        if rw.place_shaping == "reciprocal":
            precision = phi
        else:
            precision = _shaped(rw.gamma, phi, tr.place_potential)
        place = {"precision": precision, "success": rw.place_success if success else 0.0, "collision": collision}

        tr.goal_name, tr.goal_distance, tr.place_potential, tr.pick_potential = goal, dist, phi, pick_phi
        tr.prev_action = [float(a) for a in action]
        return {Expert.NAV.value: nav, Expert.PICK.value: pick, Expert.PLACE.value: place}

    def failure_reason(self, p: Predicates, unstable: bool) -> FailureReason:
        if unstable:
            return FailureReason.PHYSICS_UNSTABLE
        if p.collision_static:
            return FailureReason.COLLISION_STATIC
        if p.collision_obstacle:
            return FailureReason.COLLISION_OBSTACLE
        if self.ph.pallet_tilt() > math.radians(self.tol.tipped_deg):
            return FailureReason.CARGO_TIPPED
        return FailureReason.NONE
