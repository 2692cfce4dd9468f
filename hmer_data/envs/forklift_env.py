"""``hmer/ForkliftWarehouse-v0``: an autonomous forklift's long-horizon pick-and-place task."""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hmer_data.envs import layout as L
from hmer_data.envs.obstacles import ObstacleSet, ObstacleSpec, sample_obstacles
from hmer_data.envs.perturb import Perturbation, Perturber
from hmer_data.envs.physics import ForkliftPhysics
from hmer_data.envs.scene import MAX_OBSTACLES, YAW_INERTIA
from hmer_data.envs.sensors import FrontCamera, Lidar
from hmer_data.envs.task import RewardConfig, Targets, Task, Tolerances, Tracker
from hmer_data.keys import (
    ACTION_NAMES,
    EXPERTS,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_POSE_ERROR,
    OBS_STATE,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    FailureReason,
    Stage,
)

logger = logging.getLogger(__name__)

ENV_ID = "hmer/ForkliftWarehouse-v0"
ENV_VERSION = 0
SUBTASKS = ("full", "nav", "pick", "place")


@dataclass(frozen=True)
class DomainRandomization:
    """Per-episode randomisation ranges (frozen v0 defaults)."""

    cargo_kg: tuple[float, float] = (200.0, 700.0)  # bale mass on the 25 kg pallet
    floor_friction: tuple[float, float] = (0.6, 1.0)
    obstacles: tuple[int, int] = (2, 4)  # how many moving obstacles (inclusive)
    start_xy_m: float = 0.3  # start pose: dock pose +- this in x and y
    start_yaw_deg: float = 8.0
    cargo_xy_m: float = 0.35  # pallet: pick-zone centre +- this in x and y
    cargo_yaw_deg: float = 10.0


@dataclass(frozen=True)
class EnvConfig:
    """Everything that configures the env. The defaults are the frozen v0 task."""

    control_hz: float = 10.0
    """Control frequency; physics runs at 1 kHz, so each action spans 1000 / control_hz substeps."""
    max_episode_steps: int = 2400
    """Truncate after this many control steps (240 s at 10 Hz)."""
    v_max: float = 2.0
    """|v| at action 1 [m/s]."""
    omega_max: float = 0.8
    """|omega| at action 1 [rad/s]."""
    h_dot_max: float = 0.3
    """Fork lift speed at action 1 [m/s]."""
    accel_max: float = 1.0
    """Drive force limit as an acceleration of the empty vehicle [m/s^2]."""
    yaw_accel_max: float = 1.5
    """Steering torque limit as a yaw acceleration of the empty vehicle [rad/s^2]."""
    clamp_on: float = 0.5
    """The clamp latches when its action exceeds this and the load is seated..."""
    clamp_off: float = -0.5
    """...and opens when it falls below this (hysteresis: no chatter under exploration noise)."""
    camera: bool = False
    """Include ``observation.images.front``; it is rendered only while ``request_camera(True)``."""
    camera_always: bool = False
    """Render the camera at every step (otherwise only on request; a zero frame when not rendered)."""
    lidar_max_range: float = 12.0
    lidar_noise_std: float = 0.02
    lidar_dropout: float = 0.005
    pose_noise_m: float = 0.01
    """Std of the perceived load position error [m]."""
    pose_noise_rad: float = 0.01
    """Std of the perceived load orientation error [rad]."""
    obstacle_yield_gap: float = 0.3
    """Obstacles turn back rather than come closer than this to the forklift [m]."""
    info: str = "full"
    """"full": every field of the info dict; "compact": stage, per-expert rewards, outcome and
    release fields only, for vector envs whose info crosses a process boundary each step (the
    planner runs inside each worker and reads the full info there)."""
    randomization: DomainRandomization = field(default_factory=DomainRandomization)
    tolerances: Tolerances = field(default_factory=Tolerances)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    perturb: Perturbation = field(default_factory=Perturbation)
    """Conditions beyond training (``envs.perturb``); none by default."""

    def __post_init__(self) -> None:
        if not (1000.0 / self.control_hz).is_integer() or self.control_hz <= 0:
            raise ValueError(f"control_hz must divide 1000 Hz physics, got {self.control_hz}")
        if self.clamp_off >= self.clamp_on:
            raise ValueError(f"clamp_off ({self.clamp_off}) must be below clamp_on ({self.clamp_on})")
        if self.max_episode_steps <= 0:
            raise ValueError("max_episode_steps must be positive")
        if self.info not in ("full", "compact"):
            raise ValueError(f"info must be 'full' or 'compact', got {self.info!r}")

    @property
    def substeps(self) -> int:
        return int(round(1000.0 / self.control_hz))


@dataclass
class Scenario:
    """One episode's randomised draw: everything the physics needs besides its state."""

    task: str
    cargo_kg: float
    floor_friction: float
    start_pose: L.Pose2D
    cargo_pose: L.Pose2D
    bay: int
    obstacles: list[ObstacleSpec]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["obstacles"] = [o.to_dict() for o in self.obstacles]
        return d


class ForkliftWarehouseEnv(gym.Env):
    """Autonomous forklift in a 20 m x 20 m warehouse: depart, pick a pallet, transport, place it.

    **Task.** The forklift starts at the dock, drives to the pick zone, finds the pallet (a cotton
    bale on a stringer pallet at a random pose) with its fork camera, inserts the tines into the
    pockets, lifts the load by contact, drives through moving obstacles to one of eight floor bays
    of the north rack and sets the load down within tolerance, then withdraws the forks.

    **Physics.** MuJoCo, 1 ms timestep, implicit-fast integrator; each action is held for
    ``1000 / control_hz`` substeps stepped in C. The chassis (3 t) moves on planar joints, driven in
    its body frame at the drive axle by a velocity servo whose force limit is the acceleration limit;
    a lateral "tyre" servo at the same site, bounded by mu * m * g, makes it non-holonomic. The
    carriage slides on the mast under an integrated-velocity actuator that holds its height under
    load. Tines are real boxes that enter the pallet pockets and lift it by contact; the clamp is a
    weld activated at the current relative pose, only when the load is seated.

    **Action** ``Box(-1, 1, (4,))``:

    ====  ========  ==========================================================  ==========
    idx   name      meaning                                                     scale
    ====  ========  ==========================================================  ==========
    0     v         forward speed command at the drive axle                     v_max m/s
    1     omega     yaw-rate command                                            omega_max
    2     h_dot     fork lift speed command                                     h_dot_max
    3     clamp     > clamp_on latches (if seated), < clamp_off opens; between  --
                    the two the clamp keeps its state
    ====  ========  ==========================================================  ==========

    **Observation** (a ``Dict``, keys from :mod:`hmer_data.keys`):

    - ``observation.lidar`` float32[360]: ranges [m], beam k at k degrees CCW from forward,
      ``lidar_max_range`` when nothing is hit; the vehicle and a carried load are never seen.
    - ``observation.images.front`` uint8[84, 84, 3] (only with ``camera=True``): the fork camera.
    - ``observation.state`` float32[6]: ``STATE_NAMES`` = v, omega, fork_height, fork_velocity,
      clamp, load_kg.
    - ``observation.goal`` float32[6]: ``GOAL_NAMES`` = dx, dy, distance, bearing, sin_dyaw,
      cos_dyaw of the current stage's target in the body frame: the pick-zone approach pose before
      loading, the slot approach pose once loaded. The pallet's exact pose is never in it.
    - ``observation.pose_error`` float32[7]: ``POSE_ERROR_NAMES`` = the load's pose error to the slot
      in the slot frame (dx, dy, dz [m], droll, dpitch, dyaw [rad]) with Gaussian perception noise,
      and a valid flag; all zeros while the forks do not hold the load.

    **Rewards.** The env's own reward is the task reward: 1 on success, else 0. Each expert's
    reward is in ``info["rewards"][expert]`` and its terms in ``info["reward_terms"][expert]``; the
    terms sum exactly to the reward:

    - nav: progress = k_p (d_{t-1} - d_t) toward the current goal position (0 when the goal
      changes), time = c_t, smoothness = c_s ||a_t[:2] - a_{t-1}[:2]||^2, collision = c_c.
    - pick: position = c_p ||p_seat - p_load||, orientation = c_q 2 acos |<q_carriage, q_load>|,
      or each as gamma Phi(s') - Phi(s) with Phi that term when ``pick_shaping="potential"``;
      lift = c_l while lifted and clamped, collision = c_c.
    - place: precision = lambda / (d + eps) with d = planar error + w_ang |yaw error|
      (eq. 2 of the paper), or gamma Phi(s') - Phi(s) with Phi = lambda / (d + eps) when
      ``place_shaping="potential"``; success = R_success on the success step; collision = c_c.

    **Termination** (``terminated=True``): success (stage ``released`` with the load within
    ``slot_pos_m`` and ``slot_yaw_deg`` of the slot, forks clear and clamp open), a collision with a
    wall, rack or moving obstacle, the pallet tipped past ``tipped_deg``, or a physics instability
    (NaN or a MuJoCo warning). **Truncation**: ``max_episode_steps`` (failure reason ``timeout``).

    **Info** (``info="full"``, the default; ``"compact"`` keeps stage, rewards, outcome and release
    fields): ``stage``, ``predicates``, ``targets``, ``rewards``, ``reward_terms``, ``is_success``,
    ``collision``, ``failure_reason``, ``cycle_time_s``, ``release`` (True on a set-down in the
    slot), ``placement_error_cm`` / ``placement_error_deg`` (present only on a release step),
    ``image_rendered`` and ``privileged`` ground truth (``base_pose``, ``cargo_pose``).

    **Resets.** ``reset(seed)`` starts the full task at the dock. ``options={"task": "nav" | "pick"
    | "place"}`` starts one expert's situation: nav anywhere in the aisles heading for the pick zone,
    pick near the pick-zone approach pose, place with a seated, lifted, clamped load near the slot
    approach pose. ``options={"state": env.get_handover_state()}`` restores a saved state exactly.

    **Arguments**: an :class:`EnvConfig` (``config=``) or its fields as keyword arguments.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides: Any):
        cfg = config or EnvConfig()
        if overrides:
            cfg = replace(cfg, **overrides)
        self.cfg = cfg
        self.layout = L.V0_LAYOUT
        self.render_mode = render_mode
        self.physics = ForkliftPhysics(self.layout, max_obstacles=MAX_OBSTACLES + cfg.perturb.extra_obstacles)
        self.perturber = Perturber(cfg.perturb, 1.0 / cfg.control_hz) if cfg.perturb.active else None
        self.lidar = Lidar(self.physics, cfg.lidar_max_range, cfg.lidar_noise_std, cfg.lidar_dropout)
        self.camera = FrontCamera(self.physics)
        self._view: FrontCamera | None = None
        self.obstacles = ObstacleSet(self.physics, self.layout, cfg.obstacle_yield_gap)
        self.task = Task(self.physics, self.layout, cfg.tolerances, cfg.rewards)
        self._set_vehicle_limits()

        obs = {
            OBS_LIDAR: spaces.Box(0.0, cfg.lidar_max_range, (LIDAR_BEAMS,), np.float32),
            OBS_STATE: spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), np.float32),
            OBS_GOAL: spaces.Box(-np.inf, np.inf, (len(GOAL_NAMES),), np.float32),
            OBS_POSE_ERROR: spaces.Box(-np.inf, np.inf, (len(POSE_ERROR_NAMES),), np.float32),
        }
        if cfg.camera:
            obs[OBS_IMAGE_FRONT] = spaces.Box(0, 255, IMAGE_SHAPE, np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), np.float32)

        self._pose_noise = np.array([cfg.pose_noise_m] * 3 + [cfg.pose_noise_rad] * 3)
        self.scenario: Scenario | None = None
        self._camera_requested = cfg.camera_always
        self._steps = 0
        self._done = False

    # -- configuration of the vehicle -------------------------------------------------------------
    def _set_vehicle_limits(self) -> None:
        m, a = self.physics.model, self.physics.act
        mass = self.physics.vehicle_mass
        m.actuator_forcerange[a["drive"]] = (-mass * self.cfg.accel_max, mass * self.cfg.accel_max)
        m.actuator_forcerange[a["steer"]] = (-YAW_INERTIA * self.cfg.yaw_accel_max, YAW_INERTIA * self.cfg.yaw_accel_max)

    def request_camera(self, enabled: bool) -> None:
        """Render the fork camera from the next observation on (the planner asks while picking)."""
        self._camera_requested = enabled or self.cfg.camera_always

    @property
    def camera_requested(self) -> bool:
        """Whether the next observation renders the fork camera.

        Settable, as ``request_camera``, so a vector env's ``set_attr`` can ask per sub-environment.
        """
        return self._camera_requested

    @camera_requested.setter
    def camera_requested(self, enabled: bool) -> None:
        self.request_camera(bool(enabled))

    # -- scenario ---------------------------------------------------------------------------------
    def _sample_scenario(self, task: str) -> Scenario:
        rng, dr, lay = self.np_random, self.cfg.randomization, self.layout
        u = rng.uniform
        cx, cy = lay.pick_zone_center
        cargo = (
            cx + u(-dr.cargo_xy_m, dr.cargo_xy_m),
            cy + u(-dr.cargo_xy_m, dr.cargo_xy_m),
            math.radians(u(-dr.cargo_yaw_deg, dr.cargo_yaw_deg)),
        )
        bay = int(rng.integers(lay.n_bays))
        if task == "full":
            dx, dy, dyaw = lay.dock_pose
            start = (
                dx + u(-dr.start_xy_m, dr.start_xy_m),
                dy + u(-dr.start_xy_m, dr.start_xy_m),
                dyaw + math.radians(u(-dr.start_yaw_deg, dr.start_yaw_deg)),
            )
        elif task == "nav":
            start = self._free_pose(rng)
        elif task == "pick":
            ax, ay, ayaw = lay.pick_approach
            start = (ax + u(-0.4, 0.3), ay + u(-0.3, 0.3), ayaw + math.radians(u(-8.0, 8.0)))
        else:  # place: near the slot approach pose, load on the forks
            sx, sy, syaw = lay.slot_approach(bay)
            start = (sx + u(-0.15, 0.15), sy + u(-0.3, 0.3), syaw + math.radians(u(-5.0, 5.0)))
        sc = Scenario(
            task=task,
            cargo_kg=float(u(*dr.cargo_kg)),
            floor_friction=float(u(*dr.floor_friction)),
            start_pose=tuple(float(v) for v in start),  # type: ignore[arg-type]
            cargo_pose=tuple(float(v) for v in cargo),  # type: ignore[arg-type]
            bay=bay,
            obstacles=sample_obstacles(rng, lay, dr.obstacles),
        )
        return sc

    def _perturbed(self, v0: Scenario) -> Scenario:
        """The scenario beyond the randomisation's ranges, drawn after (and apart from) the v0 draw."""
        pt, p = self.perturber, self.cfg.perturb
        assert pt is not None
        sc = copy.deepcopy(v0)
        sc.cargo_kg, sc.floor_friction, sc.cargo_pose = pt.scenario_values(
            sc.cargo_kg, sc.floor_friction, sc.cargo_pose, self.layout.pick_zone_center
        )
        if p.extra_obstacles:
            sc.obstacles = sc.obstacles + sample_obstacles(pt.rng, self.layout, (p.extra_obstacles, p.extra_obstacles))
        if p.obstacle_speed != 1.0:
            sc.obstacles = [replace(o, speed=o.speed * p.obstacle_speed) for o in sc.obstacles]
        return sc

    # Aisle points for navigation sub-task resets; a start that touches anything is drawn again.
    _NAV_STARTS = ((-6.0, -5.0), (-2.0, -5.5), (1.5, -7.0), (-6.5, 4.5), (-1.0, 4.8), (6.5, 4.5), (7.0, -1.5), (-6.8, -1.8), (0.0, -2.0))

    def _free_pose(self, rng: np.random.Generator) -> L.Pose2D:
        x, y = self._NAV_STARTS[int(rng.integers(len(self._NAV_STARTS)))]
        return (x + rng.uniform(-0.3, 0.3), y + rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi))

    def _apply_scenario(self, sc: Scenario) -> None:
        ph = self.physics
        ph.reset()
        ph.set_cargo_mass(sc.cargo_kg)
        ph.set_floor_friction(sc.floor_friction)
        ph.set_base_pose(sc.start_pose)
        ph.set_fork_height(0.0)
        ph.set_pallet_pose2d(sc.cargo_pose)
        self.obstacles.configure(sc.obstacles)
        self.obstacles.reset_positions()
        self.task.targets = self._targets(sc)
        self._targets_dict = self.task.targets.to_dict()
        self.task.obstacle_radii = self.obstacles.radii
        self.task.tracker = Tracker()
        if sc.task == "place":
            self._mount_load(lift=0.15)
        ph.forward()

    def _targets(self, sc: Scenario) -> Targets:
        return Targets(self.layout.pick_approach, self.layout.slot_approach(sc.bay), self.layout.slot_pose(sc.bay))

    def _mount_load(self, lift: float) -> None:
        """Put the pallet seated on the tines at fork height ``lift`` and latch the clamp."""
        ph = self.physics
        ph.set_fork_height(lift)
        ph.forward()
        seat = np.asarray(L.SEAT_IN_CARRIAGE)
        pos = ph.carriage_pos() + ph.carriage_mat() @ seat
        ph.set_pallet_pose(pos, ph.carriage_quat().copy())
        ph.forward()
        ph.engage_clamp()

    # -- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            return self._restore(options["state"])
        task = options.get("task", "full")
        if task not in SUBTASKS:
            raise ValueError(f"options['task'] must be one of {SUBTASKS}, got {task!r}")
        self._draw_clear_start(lambda: self._sample_scenario(task), task, "")
        if self.perturber is not None:
            # After the v0 draw, so that the seed's scenario stays the one every method meets unperturbed;
            # only the perturbation's own draws (extra obstacles, the pallet's side) are drawn again.
            self.perturber.reset(seed if seed is not None else int(self.np_random.integers(2**62)))
            v0 = self.scenario
            self._draw_clear_start(lambda: self._perturbed(v0), task, " under the perturbation")
        self._steps = 0
        if task == "place":
            for _ in range(3):  # let the mounted load settle on the tines
                self.physics.set_controls(0.0, 0.0, 0.0)
                self.physics.step(self.cfg.substeps)
        self._done = False
        self._camera_requested = self.cfg.camera_always or task == "pick"
        self.physics.new_warnings()
        p = self.task.predicates()
        stage = self.task.stage_of(p)
        self.task.tracker.stage = stage.value
        obs = self._observation(p, stage)
        info = self._info(p, stage, None, False, FailureReason.NONE, release=None)
        self._last = (obs, info)
        return obs, info

    def _draw_clear_start(self, draw, task: str, where: str) -> None:
        """Apply ``draw()``'s scenario, drawing again while its start touches anything."""
        for _ in range(50):
            self.scenario = draw()
            self._apply_scenario(self.scenario)
            if self._start_is_clear(carrying=task == "place"):
                return
        raise RuntimeError(f"could not draw a collision-free start for task {task!r}{where}")

    def _start_is_clear(self, carrying: bool, margin: float = 0.5) -> bool:
        """No contact with static geometry, and every moving obstacle ``margin`` away."""
        p = self.task.predicates()
        if p.collision_static:
            return False
        if len(self.obstacles.radii) == 0:
            return True
        n = len(self.obstacles.radii)
        gaps = self.task.footprint_gap(self.physics.obstacle_xy()[:n].tolist(), self.obstacles.radii.tolist(), carrying=carrying)
        return min(gaps) > margin

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(len(ACTION_NAMES)), -1.0, 1.0)
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {action}")
        cfg, ph, task = self.cfg, self.physics, self.task
        cmd = a if self.perturber is None else self.perturber.delayed(a)  # what the actuators act on

        # Clamp latch with hysteresis; it engages only on a seated load.
        if cmd[3] > cfg.clamp_on and not ph.clamp_engaged():
            if task.predicates().load_seated:
                ph.engage_clamp()
        elif cmd[3] < cfg.clamp_off and ph.clamp_engaged():
            ph.release_clamp()

        ph.set_controls(cmd[0] * cfg.v_max, cmd[1] * cfg.omega_max, cmd[2] * cfg.h_dot_max)
        # Obstacles take their positions for this control step first, so the physics, the scan
        # and the collision check all see the same ones.
        self.obstacles.advance(1.0 / cfg.control_hz, task.footprint_gap)
        ph.step(cfg.substeps)
        self._steps += 1

        warnings = ph.new_warnings()
        unstable = warnings > 0 or not ph.is_finite()
        if unstable:
            logger.warning("physics instability at t=%.2f s (%d new MuJoCo warnings); episode aborted", ph.sim_time(), warnings)
        p = task.predicates()
        stage = task.stage_of(p)
        prev = Stage(task.tracker.stage)
        release = None
        if prev == Stage.CARRYING and stage in (Stage.PLACED, Stage.RELEASED):
            dist, yaw = task.slot_error()
            release = (100.0 * dist, math.degrees(yaw))
            task.tracker.releases.append(list(release))
        elif prev == Stage.CARRYING and stage == Stage.UNLOADED:
            task.tracker.drops += 1
        task.tracker.stage = stage.value

        success = (not unstable) and task.is_success(stage) and not p.collision
        failure = task.failure_reason(p, unstable)
        terminated = success or failure != FailureReason.NONE
        truncated = (not terminated) and self._steps >= cfg.max_episode_steps
        if truncated:
            failure = FailureReason.TIMEOUT
        if success:
            task.tracker.success_time = ph.sim_time()
        self._done = terminated or truncated

        terms = task.reward_terms(p, stage, a, success)
        obs = self._observation(p, stage)
        info = self._info(p, stage, terms, success, failure, release)
        self._last = (obs, info)
        return obs, (1.0 if success else 0.0), terminated, truncated, info

    # -- observation and info -----------------------------------------------------------------------
    def _observation(self, p, stage: Stage) -> dict[str, np.ndarray]:
        ph, task, rng = self.physics, self.task, self.np_random
        v, omega = ph.base_velocity()
        state = np.array([v, omega, ph.fork_height(), ph.fork_velocity(), float(p.clamp), ph.lift_load_kg()], dtype=np.float32)
        holding = p.forks_inserted and stage in (Stage.CARRYING, Stage.PLACED)
        pose_err = np.zeros(len(POSE_ERROR_NAMES), dtype=np.float32)
        if holding:
            pose_err[:6] = task.pose_error() + rng.normal(0.0, 1.0, 6) * self._pose_noise
            pose_err[6] = 1.0
        pt = self.perturber
        pose = ph.base_pose()
        scan = self.lidar.scan(pose[2], stage == Stage.CARRYING, rng)
        # The localised pose: the true one, unless a perturbation adds noise or drift to it; the goal
        # vector is computed from it, as the vehicle can know its goal only through its localisation.
        self._localised = pose if pt is None else pt.localise(pose)
        obs = {
            OBS_LIDAR: scan if pt is None else pt.lidar(scan, self.cfg.lidar_max_range),
            OBS_STATE: state,
            OBS_GOAL: task.goal_vector(task.goal_name_for(stage), self._localised),
            OBS_POSE_ERROR: pose_err if pt is None else pt.pose_error(pose_err),
        }
        self._image_rendered = False
        if self.cfg.camera:
            if self._camera_requested:
                img = self.camera.render()
                obs[OBS_IMAGE_FRONT] = img if pt is None else pt.image(img)
                self._image_rendered = True
            else:
                obs[OBS_IMAGE_FRONT] = np.zeros(IMAGE_SHAPE, dtype=np.uint8)
        return obs

    def _info(self, p, stage: Stage, terms, success: bool, failure: FailureReason, release) -> dict[str, Any]:
        ph, task = self.physics, self.task
        if terms is None:
            terms = {e: {} for e in EXPERTS}
        pos = ph.pallet_pos()
        info = {
            "stage": stage.value,
            "rewards": {e: float(sum(t.values())) for e, t in terms.items()},
            "is_success": success,
            "collision": p.collision,
            "failure_reason": failure.value,
            "cycle_time_s": ph.sim_time(),
            "release": release is not None,
            "releases": len(task.tracker.releases),
        }
        if self.cfg.info == "full":
            info["predicates"] = p.to_dict()
            info["targets"] = {k: list(v) for k, v in self._targets_dict.items()}
            info["reward_terms"] = terms
            info["image_rendered"] = self._image_rendered
            info["privileged"] = {
                "base_pose": np.array(ph.base_pose()),
                "cargo_pose": np.concatenate([pos, ph.pallet_quat()]),
            }
            info["localisation"] = {"base_pose": np.array(self._localised)}
        if release is not None:
            info["placement_error_cm"], info["placement_error_deg"] = release
        return info

    # -- handover states ----------------------------------------------------------------------------
    def get_handover_state(self) -> dict[str, Any]:
        """Everything needed to resume this exact situation later, e.g. as a sub-task reset.

        Restoring it with ``reset(options={"state": ...})`` returns the observation and info of the
        moment it was saved, and every later step equals the original's (noise included).
        """
        assert self.scenario is not None, "reset() first"
        obs, info = self._last
        return {
            "env_version": ENV_VERSION,
            "scenario": copy.deepcopy(self.scenario),
            "physics": self.physics.get_state(),
            "clamp_relpose": self.physics.model.eq_data[self.physics.eq_clamp].copy(),
            "tracker": copy.deepcopy(self.task.tracker),
            "steps": self._steps,
            "done": self._done,
            "camera_requested": self._camera_requested,
            "rng": copy.deepcopy(self.np_random.bit_generator.state),
            "perturber": None if self.perturber is None else copy.deepcopy(self.perturber.get_state()),
            "localised": self._localised,
            "observation": {k: v.copy() for k, v in obs.items()},
            "info": copy.deepcopy(info),
        }

    def _restore(self, state: dict[str, Any]):
        if not isinstance(state, dict) or state.get("env_version") != ENV_VERSION:
            found = state.get("env_version") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"handover state is for env version {found}, this is v{ENV_VERSION}")
        sc: Scenario = copy.deepcopy(state["scenario"])
        self.scenario = sc
        self._apply_scenario(sc)
        # The clamp's relative pose lives in the model, not in the physics state.
        self.physics.model.eq_data[self.physics.eq_clamp] = state["clamp_relpose"]
        self.physics.set_state(state["physics"])
        self.physics.new_warnings()
        self.task.tracker = copy.deepcopy(state["tracker"])
        self._steps = int(state["steps"])
        self._done = bool(state["done"])
        self._camera_requested = bool(state["camera_requested"])
        self.np_random.bit_generator.state = copy.deepcopy(state["rng"])
        if (state.get("perturber") is None) != (self.perturber is None):
            raise ValueError("a handover state restores only into an env under the same perturbation (or none)")
        if self.perturber is not None:
            self.perturber.set_state(copy.deepcopy(state["perturber"]))
        self._localised = tuple(state.get("localised") or self.physics.base_pose())
        obs = {k: v.copy() for k, v in state["observation"].items()}
        info = copy.deepcopy(state["info"])
        self._last = (obs, info)
        return obs, info

    # -- rendering ----------------------------------------------------------------------------------
    def render(self):
        """An RGB frame of the warehouse from the ``overview`` camera (640x480)."""
        if self._view is None:
            self._view = FrontCamera(self.physics, camera="overview", shape=(480, 640, 3))
        return self._view.render()

    def close(self) -> None:
        self.camera.close()
        if self._view is not None:
            self._view.close()

    # -- convenience ----------------------------------------------------------------------------------
    @property
    def placement_errors(self) -> list[list[float]]:
        return [list(r) for r in self.task.tracker.releases]
