"""Pictures rendered by the env itself: a warehouse overview and the 84x84 fork-camera view."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from PIL import Image

from hmer_data.envs.forklift_env import ForkliftWarehouseEnv
from hmer_data.keys import OBS_IMAGE_FRONT


def _render(env: ForkliftWarehouseEnv, camera: str | mujoco.MjvCamera, shape: tuple[int, int]) -> np.ndarray:
    r = mujoco.Renderer(env.physics.model, shape[0], shape[1])
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 1
    r.update_scene(env.physics.data, camera=camera, scene_option=opt)
    img = r.render()
    r.close()
    return img


def render_pictures(out_dir: Path, seed: int = 7) -> dict[str, Path]:
    """Write ``overview.png`` (640x480), ``fork_camera.png`` (84x84) and ``fork_camera_x4.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    env = ForkliftWarehouseEnv(camera=True)
    paths = {}
    # Mid-task: the load on the forks in front of its bay, obstacles about.
    env.reset(seed=seed, options={"task": "place"})
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.0, 0.5, 0.0)
    cam.distance, cam.azimuth, cam.elevation = 23.0, 90.0, -55.0
    Image.fromarray(_render(env, cam, (480, 640))).save(out_dir / "overview.png")
    paths["overview"] = out_dir / "overview.png"
    # The pick situation: the fork camera looking at the pallet.
    obs, _ = env.reset(seed=seed, options={"task": "pick"})
    frame = obs[OBS_IMAGE_FRONT]
    Image.fromarray(frame).save(out_dir / "fork_camera.png")
    Image.fromarray(frame).resize((336, 336), Image.NEAREST).save(out_dir / "fork_camera_x4.png")
    paths["fork_camera"] = out_dir / "fork_camera.png"
    paths["fork_camera_x4"] = out_dir / "fork_camera_x4.png"
    env.close()
    return paths
