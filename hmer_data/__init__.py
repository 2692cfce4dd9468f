"""hmer-data: open tooling for long-horizon mobile manipulation learning (the HMER forklift task)."""

from __future__ import annotations

import os

# Headless offscreen rendering by default; must be decided before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
