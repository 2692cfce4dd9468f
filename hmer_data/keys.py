"""One vocabulary for the whole platform: feature keys, named vector indices, phases, stages.

Envs, planner, collectors, policies and viz import these names; none of them spells a key
or an index by hand.
"""

from __future__ import annotations

from enum import StrEnum

# ---------------------------------------------------------------------------------------------
# Feature keys (LeRobot naming).
OBS_LIDAR = "observation.lidar"
OBS_IMAGE_FRONT = "observation.images.front"
OBS_STATE = "observation.state"
OBS_GOAL = "observation.goal"
OBS_POSE_ERROR = "observation.pose_error"
ACTION = "action"
# LeRobot's policies (ACT, Diffusion) read only observation.state, observation.images.* and this key;
# each phase dataset also stores the rest of its expert's record here, concatenated (records.ENV_STATE_KEYS).
OBS_ENV_STATE = "observation.environment_state"

# Fields of the observation pipeline (``hmer_data.planner.pipeline``): what perception and memory add
# to the sensors for one expert. The demonstrator and the learned expert act on the same record.
OBS_LIDAR_DYNAMIC = "observation.lidar_dynamic"  # the scan without returns from the static map
OBS_PATH = "observation.path"  # the planner's A* path ahead, in the truck's frame
OBS_NAV_GOAL = "observation.nav_goal"  # the planner's goal for navigation, in the truck's frame
OBS_CLEARANCE = "observation.clearance"  # the static map's free space around the truck
OBS_POSE_ERROR_FILTERED = "observation.pose_error_filtered"  # low-pass filtered pose error of the load
OBS_PLACE_MEMORY = "observation.place_memory"
OBS_TARGET = "observation.target"  # the perceived pallet relative to the seated pose (picking)
OBS_OBSTACLES = "observation.obstacles"  # gaps to the moving obstacles where the navigator would meet them
# The manoeuvre the acting controller chose at the previous step (one-hot over the expert's
# MANOEUVRES; the expert's first manoeuvre after each hand-over). Fed back from the controller, never
# computed from the current record: it lets a learner keep hysteresis without being handed the decision.
OBS_PREV_MANOEUVRE = "observation.previous_manoeuvre"
# The nav and pick experts' own discrete decision of the step (class index into MANOEUVRES[expert]),
# stored beside ``action`` in their phase datasets; NO_MANOEUVRE where no expert chose one (recovery).
MANOEUVRE = "manoeuvre"
NO_MANOEUVRE = -1

# Named indices of the vectors above, each with its meaning (units in brackets; the dataset cards print them).
ACTION_MEANING: dict[str, str] = {
    "v": "forward speed command, in [-1, 1] x v_max (2 m/s)",
    "omega": "yaw-rate command, in [-1, 1] x omega_max (0.8 rad/s)",
    "h_dot": "fork lift speed command, in [-1, 1] x h_dot_max (0.3 m/s); the experts use -1 (lower), 0 (hold), +1 (raise)",
    "clamp": "> 0.5 latches (if seated), < -0.5 opens, between keeps the state; the pick and place experts command it as a level, +1 closed and -1 open (the navigation expert leaves it at 0)",
}
ACTION_NAMES = tuple(ACTION_MEANING)
STATE_MEANING: dict[str, str] = {
    "v": "forward speed of the drive axle [m/s]",
    "omega": "yaw rate [rad/s]",
    "fork_height": "carriage height above its lowest position [m]",
    "fork_velocity": "carriage vertical speed [m/s]",
    "clamp": "clamp latched: 1.0, else 0.0",
    "load_kg": "load on the forks from the lift cylinder force [kg]",
}
STATE_NAMES = tuple(STATE_MEANING)
GOAL_MEANING: dict[str, str] = {
    "dx": "goal position in the body frame, forward [m]",
    "dy": "goal position in the body frame, left [m]",
    "distance": "polar distance to the goal [m]",
    "bearing": "polar bearing of the goal, CCW from forward [rad]",
    "sin_dyaw": "sine of the heading error to the goal heading",
    "cos_dyaw": "cosine of the heading error to the goal heading",
}
GOAL_NAMES = tuple(GOAL_MEANING)
POSE_ERROR_MEANING: dict[str, str] = {
    "dx": "carried load position minus slot position, slot frame [m]",
    "dy": "as dx, lateral [m]",
    "dz": "as dx, vertical [m]",
    "droll": "load roll relative to the slot [rad]",
    "dpitch": "load pitch relative to the slot [rad]",
    "dyaw": "load yaw relative to the slot [rad]",
    "valid": "1.0 while a load is on the forks, else 0.0 (and the rest zeros)",
}
POSE_ERROR_NAMES = tuple(POSE_ERROR_MEANING)

# The nav record. Frame: the truck's drive axle (its rotation centre), x forward, y left.
PATH_AHEAD_M = (1.4, 2.5, 4.0)  # the path points' distances along the path from the drive axle [m]
PATH_MEANING: dict[str, str] = {
    "x_1": f"the planner's A* path point {PATH_AHEAD_M[0]} m from the drive axle (the goal if the path ends sooner), forward [m]",
    "y_1": "as x_1, to the left [m]",
    "x_2": f"the path point {PATH_AHEAD_M[1]} m away, forward [m]",
    "y_2": "as x_2, to the left [m]",
    "x_3": f"the path point {PATH_AHEAD_M[2]} m away, forward [m]",
    "y_3": "as x_3, to the left [m]",
    "valid": "1.0 while the planner has a path, else 0.0 (and the rest zeros)",
}
PATH_NAMES = tuple(PATH_MEANING)
NAV_GOAL_MEANING: dict[str, str] = {
    "dx": "the planner's goal pose's drive axle, forward of the truck's drive axle [m]",
    "dy": "as dx, to the left [m]",
    "sin_dyaw": "sine of the heading error to the goal heading",
    "cos_dyaw": "cosine of the heading error to the goal heading",
}
NAV_GOAL_NAMES = tuple(NAV_GOAL_MEANING)
CLEARANCE_MEANING: dict[str, str] = {
    "here": "distance from the drive axle to the static map [m]",
    "ahead": "the same 0.6 m ahead of the axle [m]",
    "behind": "the same 0.6 m behind the axle [m]",
}
CLEARANCE_NAMES = tuple(CLEARANCE_MEANING)
OBSTACLE_MEANING: dict[str, str] = {
    "ahead_m": "the nearest moving obstacle in the 2 m corridor ahead, from the front of the forks or load (12 m if none) [m]",
    "sweep_m": "the nearest moving obstacle from the drive axle, in any direction (12 m if none) [m]",
    "behind_m": "the nearest moving obstacle in the 2 m corridor behind, from the drive axle (12 m if none) [m]",
}
OBSTACLE_NAMES = tuple(OBSTACLE_MEANING)
NAV_MANOEUVRE_MEANING: dict[str, str] = {
    "drive": "follow the path (pure pursuit)",
    "turn_left": "turn on the spot towards the path point, counter-clockwise",
    "turn_right": "as turn_left, clockwise",
    "creep_forward": "with too little room to turn, drive straight ahead until there is",
    "creep_back": "as creep_forward, straight back",
    "align_left": "at the goal position, turn to the goal heading counter-clockwise, creeping onto the goal",
    "align_right": "as align_left, clockwise",
    "wait": "a moving obstacle where the chosen motion would meet it, stand still until it has gone",
}
NAV_MANOEUVRES = tuple(NAV_MANOEUVRE_MEANING)
PICK_MANOEUVRE_MEANING: dict[str, str] = {
    "search": "the pallet not measured yet, turn on the spot",
    "approach": "drive the drive axle onto the pallet's axis, short of the standoff",
    "back_up": "too close to the pallet to converge, back to the standoff",
    "turn": "the axle on the axis, turn onto the axis on the spot",
    "insert": "drive the tines in, steering onto the axis",
    "seat": "at the face, creep until the load is seated, the clamp closed",
    "lift": "latched, lift to the carry height, then hold",
}
PICK_MANOEUVRES = tuple(PICK_MANOEUVRE_MEANING)
PLACE_MEMORY_MEANING: dict[str, str] = {
    "retreat_m": "distance backed out since the clamp opened, 0 while it is closed [m]",
}
PLACE_MEMORY_NAMES = tuple(PLACE_MEMORY_MEANING)
TARGET_MEANING: dict[str, str] = {
    "along": "truck base minus its seated pose, along the perceived pallet axis (negative: short of it) [m]",
    "lateral": "truck base offset from the pallet axis, to the axis' left [m]",
    "dyaw": "truck heading minus the pallet axis [rad]",
    "face_m": "LiDAR range to the load's face straight ahead (12 m if none) [m]",
    "valid": "1.0 once the pallet has been measured, else 0.0 (and the rest zeros)",
}
TARGET_NAMES = tuple(TARGET_MEANING)

LIDAR_BEAMS = 360
IMAGE_SHAPE = (84, 84, 3)


def index(names: tuple[str, ...], name: str) -> int:
    """Index of ``name`` in one of the name tuples above, with a clear error."""
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"{name!r} is not one of {names}") from None


# ---------------------------------------------------------------------------------------------
# Experts (= phases of the datasets) and the task stage derived from physics.
class Expert(StrEnum):
    """The three heterogeneous experts; also the names of the phase datasets."""

    NAV = "nav"
    PICK = "pick"
    PLACE = "place"


EXPERTS: tuple[str, ...] = tuple(e.value for e in Expert)

# Each expert's manoeuvres (its categorical decision); the placer has none.
MANOEUVRES: dict[Expert, tuple[str, ...]] = {Expert.NAV: NAV_MANOEUVRES, Expert.PICK: PICK_MANOEUVRES, Expert.PLACE: ()}


class Stage(StrEnum):
    """Canonical task stage, derived from physics only (never from who is acting)."""

    UNLOADED = "unloaded"  # the load rests on the floor, not in the slot
    CARRYING = "carrying"  # the load is off the floor, held by the forks
    PLACED = "placed"  # the load rests in the slot, forks still engaged
    RELEASED = "released"  # the load rests in the slot, forks withdrawn and clamp open


class FailureReason(StrEnum):
    """Why an episode ended without success (``NONE`` while running or on success)."""

    NONE = "none"
    COLLISION_STATIC = "collision_static"  # vehicle or carried load touched a wall or rack
    COLLISION_OBSTACLE = "collision_obstacle"  # footprint overlapped a moving obstacle
    CARGO_TIPPED = "cargo_tipped"  # the pallet tilted past the limit (fell off, toppled)
    PHYSICS_UNSTABLE = "physics_unstable"  # NaN or a MuJoCo warning: the step is not trusted
    TIMEOUT = "timeout"  # ran out of time (truncation)
    ABANDONED = "abandoned"  # the planner gave up (retries exhausted, or a sequence ran out)


# The vehicle's own pose from localisation against the static map (x, y, yaw). Rule-based skills
# may read it (a real forklift localises); it is not part of any learned expert's input.
LOCALISATION_POSE = "localisation.base_pose"
