"""Sensor invariants: LiDAR ranges and self-filtering, the fork camera seeing the pallet."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import NOISE_OFF

from hmer_data.envs import scene
from hmer_data.envs.obstacles import PARK_Z
from hmer_data.keys import ACTION_NAMES, IMAGE_SHAPE, OBS_IMAGE_FRONT, OBS_LIDAR, Stage

pytestmark = pytest.mark.usefixtures("mujoco_log_in_tmp")

N_ACT = len(ACTION_NAMES)
I_OMEGA, I_CLAMP = ACTION_NAMES.index("omega"), ACTION_NAMES.index("clamp")


# -- 6. LiDAR ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("beam", [0, 37, 90, 180, 291])
@pytest.mark.parametrize("distance", [1.2, 3.0])
def test_lidar_range_to_obstacle(make_env, beam, distance):
    env = make_env(**NOISE_OFF)
    u = env.unwrapped
    ph, lidar = u.physics, u.lidar
    m, d = ph.model, ph.data
    env.reset(seed=0, options={"task": "nav"})
    assert len(u.scenario.obstacles) >= 1
    ph.set_base_pose((0.0, -2.0, 0.0))  # an open aisle point
    for i in range(scene.MAX_OBSTACLES):  # park every obstacle, then bring obstacle 0 back
        d.mocap_pos[ph.mocap_obstacles[i]] = (0.0, 0.0, PARK_Z)
    ph.forward()
    yaw = ph.base_pose()[2]
    free = lidar.scan(yaw, False, None)[beam]
    radius = float(m.geom_size[ph.geom_obstacles[0], 0])
    assert free > distance + 0.5, f"precondition: beam {beam} is free beyond the obstacle (reads {free:.2f} m)"

    origin = ph.lidar_origin().copy()
    a = yaw + lidar.angles[beam]
    d.mocap_pos[ph.mocap_obstacles[0]] = (origin[0] + distance * math.cos(a), origin[1] + distance * math.sin(a), 0.0)
    ph.forward()
    ranges = lidar.scan(yaw, False, None)
    assert lidar.last_geom_ids[beam] == ph.geom_obstacles[0]
    assert ranges[beam] == pytest.approx(distance - radius, abs=0.02)
    # The obstacle is only where it was put: the opposite beam does not see it.
    opposite = (beam + len(ranges) // 2) % len(ranges)
    assert lidar.last_geom_ids[opposite] != ph.geom_obstacles[0]


def test_lidar_never_returns_vehicle_or_carried_load(make_env):
    env = make_env(**NOISE_OFF)
    u = env.unwrapped
    ph, lidar = u.physics, u.lidar
    rng = np.random.default_rng(6)
    carrying_steps, turned = 0, 0.0

    def check(obs, stage):
        ids = lidar.last_geom_ids
        hit = ids[ids >= 0]
        assert not ph.is_vehicle_geom[hit].any(), "a beam returned a forklift geom"
        if stage == Stage.CARRYING.value:
            assert not ph.is_pallet_geom[hit].any(), "a beam returned the carried pallet"
        ranges = obs[OBS_LIDAR]
        assert (ranges[ids < 0] == lidar.max_range).all(), "a beam without a return does not read max_range"
        assert (ids[ranges < lidar.max_range] >= 0).all(), "a short reading without a geom behind it"

    for seed in range(4):
        obs, info = env.reset(seed=seed, options={"task": "place"})
        assert info["stage"] == Stage.CARRYING.value
        check(obs, info["stage"])
        yaw0 = ph.base_pose()[2]
        for t in range(60):
            a = rng.uniform(-1.0, 1.0, N_ACT) * 0.3
            a[I_CLAMP] = 0.0  # keep the load clamped
            if t < 30:  # turn in place, then wander
                a[:] = 0.0
                a[I_OMEGA] = 1.0 if seed % 2 == 0 else -1.0
            obs, _, term, trunc, info = env.step(a)
            check(obs, info["stage"])
            carrying_steps += int(info["stage"] == Stage.CARRYING.value)
            if t == 29:
                turned = max(turned, abs(ph.base_pose()[2] - yaw0))
            if term or trunc:
                break
    assert carrying_steps > 100, carrying_steps
    assert turned > 1.0, "the forklift never turned in place"

    # Sanity: the same filter does see a pallet that is not carried (pick reset: pallet ahead on the floor).
    obs, info = env.reset(seed=0, options={"task": "pick"})
    check(obs, info["stage"])
    ids = lidar.last_geom_ids
    assert ph.is_pallet_geom[ids[ids >= 0]].any(), "a pallet on the floor in front is invisible to the lidar"


def test_lidar_sees_obstacles_where_they_are(make_env):
    """The scan in a step's observation shows the moving obstacles at their current positions.

    The forklift stands still, so a fresh scan of the same state (after ``forward()``) must agree with
    the observation; a stale scan would show the obstacles where they were one control step earlier,
    while the collision check already uses their new positions.
    """
    env = make_env(**NOISE_OFF)
    u = env.unwrapped
    ph, lidar = u.physics, u.lidar
    obstacle_beams, worst, worst_lag = 0, 0.0, 0.0
    for seed in range(3):
        env.reset(seed=seed, options={"task": "nav"})
        for _ in range(20):
            obs, _, term, trunc, _ = env.step(np.zeros(N_ACT))
            if term or trunc:
                break
            n = len(u.scenario.obstacles)
            lag = np.linalg.norm(ph.data.geom_xpos[ph.geom_obstacles[:n], :2] - ph.obstacle_xy()[:n], axis=1)
            ph.forward()
            fresh = lidar.scan(ph.base_pose()[2], False, None)
            obstacle_beams += int(np.isin(lidar.last_geom_ids, ph.geom_obstacles[:n]).sum())
            worst = max(worst, float(np.max(np.abs(fresh - obs[OBS_LIDAR]))))
            worst_lag = max(worst_lag, float(lag.max()))
    assert obstacle_beams > 0, "no beam hit an obstacle: nothing was compared"
    assert worst < 1e-3, f"observed scan differs from the current scene by up to {worst:.3f} m (obstacle geoms lag by {worst_lag:.3f} m)"


# -- 7. fork camera -------------------------------------------------------------------------------
def _pallet_coloured(img: np.ndarray, ref_rgbs: np.ndarray, max_angle: float = 0.02) -> np.ndarray:
    """Pixels whose colour is a shade of one of the pallet's material colours (direction in RGB space)."""
    x = img.astype(np.float64)
    norm = np.linalg.norm(x, axis=-1)
    refs = ref_rgbs / np.linalg.norm(ref_rgbs, axis=-1, keepdims=True)
    cos = np.einsum("hwc,kc->hwk", x, refs) / np.maximum(norm, 1e-9)[..., None]
    return (cos.max(axis=-1) > math.cos(max_angle)) & (norm > 20.0)


def _pallet_pixels_by_geometry(ph, renderer: mujoco.Renderer) -> np.ndarray:
    """Which fork-camera pixels show a pallet geom, from a segmentation render of the same camera."""
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 1
    renderer.update_scene(ph.data, camera="fork_cam", scene_option=opt)
    seg = renderer.render()
    ids, types = seg[..., 0], seg[..., 1]
    is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
    return is_geom & ph.is_pallet_geom[np.where(is_geom, ids, 0)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_camera_sees_pallet_on_pick_reset(make_env, seed):
    env = make_env(camera=True)
    u = env.unwrapped
    ph = u.physics
    obs, info = env.reset(seed=seed, options={"task": "pick"})
    assert info["image_rendered"]
    img = obs[OBS_IMAGE_FRONT]
    assert img.shape == IMAGE_SHAPE
    ref = np.unique(ph.model.geom_rgba[ph.pallet_geoms, :3], axis=0)  # bale and wood colours from the model

    seg = mujoco.Renderer(ph.model, IMAGE_SHAPE[0], IMAGE_SHAPE[1])
    try:
        seg.enable_segmentation_rendering()
        expected = _pallet_pixels_by_geometry(ph, seg)
        facing = _pallet_coloured(img, ref)
        # The pallet fills a real part of the frame, and the camera image shows it where the geometry says.
        assert expected.mean() > 0.02, f"pallet covers only {expected.sum()} pixels"
        assert (facing & expected).sum() >= 0.8 * expected.sum(), (int((facing & expected).sum()), int(expected.sum()))

        x, y, yaw = ph.base_pose()
        ph.set_base_pose((x, y, yaw + math.pi))
        ph.forward()
        away = _pallet_coloured(u.camera.render(), ref)
        assert _pallet_pixels_by_geometry(ph, seg).sum() == 0, "precondition: the pallet is out of view when facing away"
    finally:
        seg.close()
    assert away.sum() * 10 <= facing.sum(), (int(away.sum()), int(facing.sum()))


def test_camera_frame_is_blank_unless_requested(make_env):
    env = make_env(camera=True)
    obs, info = env.reset(seed=0)  # full task: the camera is not requested
    assert not info["image_rendered"] and not obs[OBS_IMAGE_FRONT].any()
    env.unwrapped.request_camera(True)
    obs, _, _, _, info = env.step(np.zeros(N_ACT))
    assert info["image_rendered"] and obs[OBS_IMAGE_FRONT].any()
