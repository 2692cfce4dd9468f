"""Onboard sensors: the 360-beam LiDAR, the fork camera and the load-pose perception."""

from __future__ import annotations

import math
import threading

import mujoco
import numpy as np

from hmer_data.envs import scene
from hmer_data.envs.physics import ForkliftPhysics
from hmer_data.keys import IMAGE_SHAPE, LIDAR_BEAMS


class Lidar:
    """A planar 360-beam scan from the lidar site, CCW from the vehicle's forward axis.

    The forklift, its tines (geom group 1) and, while carried, the load (group 3) are excluded by
    geom group, so no beam ever returns the vehicle itself. A beam with no return reads
    ``max_range``; dropout also reads ``max_range``.
    """

    def __init__(self, physics: ForkliftPhysics, max_range: float, noise_std: float, dropout: float):
        self.ph = physics
        self.max_range = max_range
        self.noise_std = noise_std
        self.dropout = dropout
        self.angles = np.arange(LIDAR_BEAMS) * (2 * math.pi / LIDAR_BEAMS)
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        self._vec = np.zeros((LIDAR_BEAMS, 3))
        self._dist = np.zeros(LIDAR_BEAMS)
        self._geomid = np.zeros(LIDAR_BEAMS, dtype=np.int32)
        self._groups_free = np.zeros(6, dtype=np.uint8)
        self._groups_free[[scene.GROUP_STATIC, scene.GROUP_OBSTACLE, scene.GROUP_PALLET]] = 1
        self._groups_carrying = self._groups_free.copy()
        self._groups_carrying[scene.GROUP_PALLET] = 0

    def scan(self, yaw: float, carrying: bool, rng: np.random.Generator | None) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        self._vec[:, 0] = self._cos * c - self._sin * s
        self._vec[:, 1] = self._sin * c + self._cos * s
        groups = self._groups_carrying if carrying else self._groups_free
        mujoco.mj_multiRay(
            self.ph.model, self.ph.data, self.ph.lidar_origin(), self._vec.reshape(-1), groups, True, -1,
            self._geomid, self._dist, None, LIDAR_BEAMS, self.max_range,
        )  # fmt: skip
        d = np.where(self._geomid < 0, self.max_range, self._dist)
        if rng is not None and self.noise_std > 0:
            d = d + rng.normal(0.0, self.noise_std, LIDAR_BEAMS)
        if rng is not None and self.dropout > 0:
            d = np.where(rng.random(LIDAR_BEAMS) < self.dropout, self.max_range, d)
        return np.clip(d, 0.0, self.max_range).astype(np.float32)

    @property
    def last_geom_ids(self) -> np.ndarray:
        """Geom hit by each beam of the last scan (-1: none)."""
        return self._geomid.copy()


_GL_LOCK = threading.Lock()
"""One OpenGL call at a time in a process: the sub-environments a rollout process steps in threads
(``finetune.broker``) each render their own camera, and Mesa's software rasteriser crashed there
once (a segfault in swrast_dri.so, after 6 updates of a run with two rendering sub-environments in
one process). A process has one core, so serialising costs it nothing."""


class FrontCamera:
    """The 84x84 fork camera, rendered headless only when asked for.

    The renderer (an EGL context) is created on first use, so env construction and workers that
    never look through the camera pay nothing. Shadows, reflections and multisampling are off.
    Every GL call holds ``_GL_LOCK``.
    """

    def __init__(self, physics: ForkliftPhysics, camera: str = "fork_cam", shape: tuple[int, int, int] = IMAGE_SHAPE):
        self.ph = physics
        self.camera = camera
        self.shape = shape
        self._renderer: mujoco.Renderer | None = None
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 1

    def render(self) -> np.ndarray:
        with _GL_LOCK:
            return self._render()

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.ph.model, self.shape[0], self.shape[1])
            except mujoco.FatalError as e:
                raise RuntimeError(
                    "MuJoCo could not create an offscreen OpenGL context. Headless machines need "
                    "MUJOCO_GL=egl set before mujoco is first imported (importing hmer_data first does it)."
                ) from e
            flags = self._renderer.scene.flags
            for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
                flags[f] = 0
        self._renderer.update_scene(self.ph.data, camera=self.camera, scene_option=self._option)
        return self._renderer.render()

    def close(self) -> None:
        with _GL_LOCK:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
