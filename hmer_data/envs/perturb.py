"""Conditions beyond training: perturbations of the world and its sensors, for robustness studies.

Every method is trained and measured in the v0 task: the true base pose as localisation, sensor
noise and domain randomisation inside fixed ranges. A :class:`Perturbation` takes one or more
*axes* beyond that, each at a *level* (1, 2, 3: further each time; 0 is the v0 task). It acts in
the env and its sensors, never in a controller, so every method sees the same world:

- the **localisation** the pipelines read (``info["localisation"]``) and the goal vector computed
  from it carry white noise (``localisation-noise``) or a random-walk drift (``localisation-drift``);
- the **LiDAR** gets more range noise and dropout; the **fork camera** noise, darkness and blur; the
  **pose-error sensor** more noise;
- the **scenario** draws friction, load mass, more and faster moving obstacles and pallet offsets
  outside the domain randomisation's ranges;
- the **actuators** act on the command of ``latency`` control steps ago.

The perturbation's random draws come from their own generator, seeded from the episode's seed:
the scenario the env draws is the one it draws unperturbed (the pallet, bay and obstacles; an axis
changes only what it names), so a method's results at each level pair with its results at level 0
scenario by scenario. With no axis set the env draws nothing more and every figure is the v0 one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

LEVELS = (1, 2, 3)
MODERATE = "moderate"  # every axis at level 1, at once

# The v0 ranges the levels go beyond (envs.forklift_env.DomainRandomization and EnvConfig).
V0_RANGES = {
    "lidar_noise_std": 0.02,
    "lidar_dropout": 0.005,
    "pose_noise": 0.01,
    "floor_friction": (0.6, 1.0),
    "cargo_kg": (200.0, 700.0),
    "obstacles": (2, 4),
    "cargo_xy_m": 0.35,
    "cargo_yaw_deg": 10.0,
}


@dataclass(frozen=True)
class Perturbation:
    """What a perturbed env changes; every field at its default is the v0 task.

    Noise standard deviations are added to the v0 sensors' own (they stay as they are).
    """

    loc_noise_m: float = 0.0
    """White noise on the localised position, each step [m]."""
    loc_noise_deg: float = 0.0
    """White noise on the localised heading, each step [deg]."""
    loc_drift_m: float = 0.0
    """Random-walk drift of the localised position [m per sqrt(s)]: its error grows as sqrt(t)."""
    loc_drift_deg: float = 0.0
    """Random-walk drift of the localised heading [deg per sqrt(s)]."""
    lidar_noise_m: float = 0.0
    """More range noise on every beam [m]."""
    lidar_dropout: float = 0.0
    """More beams lost (reading the maximum range), as a probability per beam."""
    camera_noise: float = 0.0
    """Gaussian pixel noise on the fork camera [0-255 scale]."""
    camera_darkness: float = 0.0
    """The fork camera's image scaled by (1 - this): a dimmer warehouse."""
    camera_blur_px: float = 0.0
    """Gaussian blur of the fork camera's image [pixels of standard deviation]."""
    pose_noise: float = 0.0
    """More noise on the load's perceived pose error [m for positions, rad for angles]."""
    floor_friction: float | None = None
    """The floor's friction, instead of the domain randomisation's draw in [0.6, 1.0]."""
    cargo_kg: float | None = None
    """The load's mass, instead of the draw in [200, 700] kg."""
    extra_obstacles: int = 0
    """Moving obstacles besides the scenario's 2 to 4 (lanes may then be shared)."""
    obstacle_speed: float = 1.0
    """Every moving obstacle's speed times this."""
    cargo_offset_m: float = 0.0
    """The pallet moved this far further from the pick zone's centre, in a random direction [m]."""
    cargo_offset_deg: float = 0.0
    """The pallet turned this much further, to a random side [deg]."""
    latency_steps: int = 0
    """The actuators act on the command of this many control steps ago (zeros at first)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and (not math.isfinite(v) or v < 0):
                raise ValueError(f"perturbation {f.name} must be finite and >= 0, got {v}")
        if self.camera_darkness >= 1.0:
            raise ValueError("camera_darkness must be below 1 (1 is a black image)")
        if self.lidar_dropout > 1.0:
            raise ValueError("lidar_dropout is a probability")
        if self.obstacle_speed <= 0:
            raise ValueError("obstacle_speed must be positive")

    @property
    def active(self) -> bool:
        return self != Perturbation()

    @property
    def localisation(self) -> bool:
        return any((self.loc_noise_m, self.loc_noise_deg, self.loc_drift_m, self.loc_drift_deg))

    def changed(self) -> dict[str, Any]:
        """The fields that differ from the v0 task."""
        base = asdict(Perturbation())
        return {k: v for k, v in asdict(self).items() if v != base[k]}


# Each axis: what it perturbs, and the fields of each of its levels 1, 2, 3.
AXES: dict[str, tuple[str, tuple[dict[str, Any], ...]]] = {
    "localisation-noise": (
        "white noise on the localised pose (m, deg)",
        (
            {"loc_noise_m": 0.05, "loc_noise_deg": 1.0},
            {"loc_noise_m": 0.15, "loc_noise_deg": 3.0},
            {"loc_noise_m": 0.3, "loc_noise_deg": 6.0},
        ),
    ),
    "localisation-drift": (
        "random-walk drift of the localised pose (m, deg per sqrt(s))",
        (
            {"loc_drift_m": 0.02, "loc_drift_deg": 0.1},
            {"loc_drift_m": 0.05, "loc_drift_deg": 0.25},
            {"loc_drift_m": 0.1, "loc_drift_deg": 0.5},
        ),
    ),
    "lidar-noise": ("more LiDAR range noise (m; v0 0.02)", ({"lidar_noise_m": 0.05}, {"lidar_noise_m": 0.1}, {"lidar_noise_m": 0.2})),
    "lidar-dropout": ("more LiDAR beams lost (v0 0.005)", ({"lidar_dropout": 0.05}, {"lidar_dropout": 0.15}, {"lidar_dropout": 0.3})),
    "camera-noise": ("fork-camera pixel noise (0-255)", ({"camera_noise": 10.0}, {"camera_noise": 25.0}, {"camera_noise": 50.0})),
    "camera-darkness": ("a dimmer fork camera (1 - scale)", ({"camera_darkness": 0.3}, {"camera_darkness": 0.5}, {"camera_darkness": 0.7})),
    "camera-blur": ("fork-camera blur (px)", ({"camera_blur_px": 1.0}, {"camera_blur_px": 2.0}, {"camera_blur_px": 3.0})),
    "pose-noise": ("more pose-error sensor noise (m, rad; v0 0.01)", ({"pose_noise": 0.02}, {"pose_noise": 0.05}, {"pose_noise": 0.1})),
    "floor-friction": (
        "floor friction below the range [0.6, 1.0]",
        ({"floor_friction": 0.5}, {"floor_friction": 0.4}, {"floor_friction": 0.3}),
    ),
    "load-mass": ("load mass above the range [200, 700] kg", ({"cargo_kg": 850.0}, {"cargo_kg": 1000.0}, {"cargo_kg": 1200.0})),
    "obstacles": ("more moving obstacles (v0: 2 to 4)", ({"extra_obstacles": 2}, {"extra_obstacles": 4}, {"extra_obstacles": 6})),
    "obstacle-speed": ("faster moving obstacles (x speed)", ({"obstacle_speed": 1.5}, {"obstacle_speed": 2.0}, {"obstacle_speed": 3.0})),
    "pallet-offset": (
        "the pallet beyond its range (+-0.35 m, +-10 deg): further (m) and turned (deg)",
        (
            {"cargo_offset_m": 0.1, "cargo_offset_deg": 3.0},
            {"cargo_offset_m": 0.2, "cargo_offset_deg": 6.0},
            {"cargo_offset_m": 0.35, "cargo_offset_deg": 10.0},
        ),
    ),
    "latency": ("actuation latency (control steps of 0.1 s)", ({"latency_steps": 1}, {"latency_steps": 2}, {"latency_steps": 4})),
}
MAX_EXTRA_OBSTACLES = max(level.get("extra_obstacles", 0) for _, levels in AXES.values() for level in levels)


def perturbation(levels: Mapping[str, int]) -> Perturbation:
    """The perturbation of the axes at their levels (0 leaves an axis as in v0); axes combine."""
    values: dict[str, Any] = {}
    for axis, level in levels.items():
        if axis not in AXES:
            raise ValueError(f"unknown perturbation axis {axis!r}; axes: {', '.join(AXES)}")
        if level not in (0, *LEVELS):
            raise ValueError(f"perturbation level of {axis} must be one of 0, {', '.join(map(str, LEVELS))}, got {level}")
        if level:
            values.update(AXES[axis][1][level - 1])
    return replace(Perturbation(), **values)


def parse_levels(specs: Iterable[str]) -> dict[str, int]:
    """``AXIS=LEVEL`` strings (and ``moderate``: every axis at 1) -> {axis: level}; an axis once."""
    out: dict[str, int] = {}
    for spec in specs:
        if spec == MODERATE:
            pairs = [(a, 1) for a in AXES]
        else:
            axis, sep, level = spec.partition("=")
            if not sep or not level.strip().lstrip("-").isdigit():
                raise ValueError(f"--perturb takes AXIS=LEVEL (or {MODERATE}), got {spec!r}; axes: {', '.join(AXES)}")
            pairs = [(axis.strip(), int(level))]
        for axis, level in pairs:
            if axis in out:
                raise ValueError(f"--perturb names {axis} twice")
            out[axis] = level
    perturbation(out)  # checks the axes and levels
    return out


class Perturber:
    """One env's perturbation state: its generator, the localisation's drift, the delayed commands."""

    def __init__(self, p: Perturbation, control_dt: float):
        self.p = p
        self.dt = control_dt
        self.rng = np.random.default_rng(0)
        self._drift = np.zeros(3)  # x, y [m], yaw [rad]
        self._queue: list[np.ndarray] = []

    def reset(self, seed: int) -> None:
        # Its own stream: the env's draws (scenario, v0 sensor noise) stay those of the v0 task.
        self.rng = np.random.default_rng([int(seed) % 2**63, 0x9E47])
        self._drift = np.zeros(3)
        self._queue = [np.zeros(4) for _ in range(self.p.latency_steps)]

    # -- the scenario ----------------------------------------------------------------------------
    def scenario_values(self, cargo_kg: float, floor_friction: float, cargo_pose, centre) -> tuple[float, float, tuple]:
        """The load mass, floor friction and pallet pose of a scenario under the perturbation."""
        p = self.p
        kg = cargo_kg if p.cargo_kg is None else p.cargo_kg
        mu = floor_friction if p.floor_friction is None else p.floor_friction
        x, y, yaw = cargo_pose
        if p.cargo_offset_m or p.cargo_offset_deg:
            # Outward from the centre, so the draw leaves the trained range by the offset.
            dx, dy = x - centre[0], y - centre[1]
            r = math.hypot(dx, dy)
            a = math.atan2(dy, dx) if r > 1e-6 else float(self.rng.uniform(-math.pi, math.pi))
            x, y = x + p.cargo_offset_m * math.cos(a), y + p.cargo_offset_m * math.sin(a)
            side = 1.0 if (yaw > 0 or (yaw == 0 and self.rng.random() < 0.5)) else -1.0
            yaw = yaw + side * math.radians(p.cargo_offset_deg)
        return float(kg), float(mu), (float(x), float(y), float(yaw))

    # -- the actuators ---------------------------------------------------------------------------
    def delayed(self, action: np.ndarray) -> np.ndarray:
        """The command the actuators act on now."""
        if not self.p.latency_steps:
            return action
        self._queue.append(np.array(action, dtype=np.float64))
        return self._queue.pop(0)

    # -- the sensors -----------------------------------------------------------------------------
    def localise(self, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        """The pose the localisation reports this step (the drift advances one control step)."""
        p, rng = self.p, self.rng
        if not p.localisation:
            return pose
        if p.loc_drift_m or p.loc_drift_deg:
            s = math.sqrt(self.dt)
            self._drift += rng.normal(0.0, 1.0, 3) * np.array([p.loc_drift_m * s, p.loc_drift_m * s, math.radians(p.loc_drift_deg) * s])
        noise = rng.normal(0.0, 1.0, 3) * np.array([p.loc_noise_m, p.loc_noise_m, math.radians(p.loc_noise_deg)])
        x, y, yaw = np.asarray(pose, dtype=np.float64) + self._drift + noise
        return float(x), float(y), float(math.atan2(math.sin(yaw), math.cos(yaw)))

    def lidar(self, scan: np.ndarray, max_range: float) -> np.ndarray:
        p = self.p
        if not (p.lidar_noise_m or p.lidar_dropout):
            return scan
        d = scan.astype(np.float64)
        if p.lidar_noise_m:
            d = d + self.rng.normal(0.0, p.lidar_noise_m, d.shape)
        if p.lidar_dropout:
            d = np.where(self.rng.random(d.shape) < p.lidar_dropout, max_range, d)
        return np.clip(d, 0.0, max_range).astype(np.float32)

    def pose_error(self, err: np.ndarray) -> np.ndarray:
        if not self.p.pose_noise or not err[6]:
            return err
        out = err.copy()
        out[:6] += self.rng.normal(0.0, self.p.pose_noise, 6).astype(np.float32)
        return out

    def image(self, img: np.ndarray) -> np.ndarray:
        p = self.p
        if not (p.camera_noise or p.camera_darkness or p.camera_blur_px):
            return img
        x = img.astype(np.float32)
        if p.camera_blur_px:
            x = gaussian_blur(x, p.camera_blur_px)
        if p.camera_darkness:
            x = x * (1.0 - p.camera_darkness)
        if p.camera_noise:
            x = x + self.rng.normal(0.0, p.camera_noise, x.shape).astype(np.float32)
        return np.clip(np.rint(x), 0, 255).astype(np.uint8)

    # -- handover states -------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state, "drift": self._drift.copy(), "queue": [q.copy() for q in self._queue]}

    def set_state(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._drift = np.array(state["drift"], dtype=np.float64)
        self._queue = [np.array(q, dtype=np.float64) for q in state["queue"]]


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """A separable Gaussian blur of an [H, W, C] image, edges repeated."""
    r = max(1, int(math.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    padded = np.pad(img, ((r, r), (0, 0), (0, 0)), mode="edge")
    rows = sum(k[i] * padded[i : i + img.shape[0]] for i in range(2 * r + 1))
    padded = np.pad(rows, ((0, 0), (r, r), (0, 0)), mode="edge")
    return sum(k[i] * padded[:, i : i + img.shape[1]] for i in range(2 * r + 1))
