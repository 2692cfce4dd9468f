"""hmer-data: open tooling for long-horizon mobile manipulation learning (the HMER forklift task)."""

from __future__ import annotations

import os

# Headless offscreen rendering by default; must be decided before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Without a GPU, EGL renders with Mesa's llvmpipe. 0 makes it rasterize in the calling thread: an
# 84x84 frame took 0.9 ms here against 1.5-1.8 ms handed to rasterizer threads (1 or one per CPU),
# the same pixels. GPU drivers ignore the variable. Read when the first GL context is created.
os.environ.setdefault("LP_NUM_THREADS", "0")

from hmer_data.quiet import quiet_video_backend_probe  # noqa: E402  (logging only; no LeRobot import)

quiet_video_backend_probe()

__version__ = "0.1.0"
