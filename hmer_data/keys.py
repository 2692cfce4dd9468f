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
# each phase dataset also stores the rest of its expert's record here, concatenated (planner.pipeline.ENV_STATE_KEYS).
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

# Named indices of the vectors above. Units in brackets.
ACTION_NAMES = ("v", "omega", "h_dot", "clamp")  # all in [-1, 1], scaled by the env
STATE_NAMES = (
    "v",  # forward speed of the drive axle [m/s]
    "omega",  # yaw rate [rad/s]
    "fork_height",  # carriage height above its lowest position [m]
    "fork_velocity",  # carriage vertical speed [m/s]
    "clamp",  # clamp latched: 1.0, else 0.0
    "load_kg",  # load on the forks from the lift cylinder force [kg]
)
GOAL_NAMES = (
    "dx",  # goal position in the body frame, forward [m]
    "dy",  # goal position in the body frame, left [m]
    "distance",  # polar distance to the goal [m]
    "bearing",  # polar bearing of the goal, CCW from forward [rad]
    "sin_dyaw",  # heading error to the goal heading
    "cos_dyaw",
)
POSE_ERROR_NAMES = (
    "dx",  # carried load position minus slot position, in the slot frame [m]
    "dy",
    "dz",
    "droll",  # load orientation relative to the slot, roll-pitch-yaw [rad]
    "dpitch",
    "dyaw",
    "valid",  # 1.0 while a load is on the forks, else 0.0 (and the rest zeros)
)

# The nav record. Frame: the truck's drive axle (its rotation centre), x forward, y left.
PATH_NAMES = (
    "x_1",  # the path point PATH_AHEAD_M[0] ahead along the path [m] (pure-pursuit look-ahead)
    "y_1",
    "x_2",  # PATH_AHEAD_M[1] ahead
    "y_2",
    "x_3",  # PATH_AHEAD_M[2] ahead
    "y_3",
    "valid",  # 1.0 if the planner has a path to the goal, else 0.0 (and the rest zeros)
)
PATH_AHEAD_M = (1.4, 2.5, 4.0)
NAV_GOAL_NAMES = (
    "dx",  # the goal pose's drive axle, forward of ours [m]
    "dy",  # and to the left [m]
    "sin_dyaw",  # heading error to the goal heading
    "cos_dyaw",
)
CLEARANCE_NAMES = (
    "here",  # distance from the drive axle to the static map [m]
    "ahead",  # the same 0.6 m ahead of the axle
    "behind",  # and 0.6 m behind it
)
OBSTACLE_NAMES = (  # from the moving-obstacle scan (lidar_dynamic); lidar_max_range when there is none
    "ahead_m",  # the nearest one in the corridor ahead, from the front of the forks or load [m]
    "sweep_m",  # the nearest one from the drive axle, in any direction (room to turn on the spot) [m]
    "behind_m",  # the nearest one in the corridor behind, from the drive axle [m]
)
NAV_MANOEUVRES = (
    "drive",  # pure pursuit along the path
    "turn_left",  # on the spot towards the path point, counter-clockwise
    "turn_right",  # clockwise
    "creep_forward",  # too little room to turn: straight ahead until there is
    "creep_back",  # the same, straight back
    "align_left",  # at the goal position: turn to the goal heading, counter-clockwise, creeping onto the goal
    "align_right",  # clockwise
    "wait",  # a moving obstacle where the manoeuvre would meet it: stand still until it has gone
)
PICK_MANOEUVRES = (
    "search",  # the pallet not measured yet: turn on the spot
    "approach",  # drive the drive axle onto the pallet's axis, short of the standoff
    "back_up",  # too close to the pallet to converge: back to the standoff
    "turn",  # the axle on the axis: turn onto it on the spot
    "insert",  # on the axis: drive the tines in, steering onto it
    "seat",  # at the face: creep until the load is seated, clamp closed
    "lift",  # latched: lift to the carry height, then hold
)
PLACE_MEMORY_NAMES = ("retreat_m",)  # distance backed out since the clamp opened (0 while it is closed) [m]
TARGET_NAMES = (
    "along",  # truck base minus its seated pose, along the pallet axis (negative: short of it) [m]
    "lateral",  # truck base offset from the pallet axis, to the axis' left [m]
    "dyaw",  # truck heading minus the pallet axis [rad]
    "face_m",  # LiDAR range to the load's face straight ahead [m] (lidar_max_range if none)
    "valid",  # 1.0 once the pallet has been measured, else 0.0 (and the rest zeros)
)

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
