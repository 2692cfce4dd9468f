"""What a skill says about itself after each step: its own module, below the controllers and the pipeline.

The controllers (``nav``, ``pick``, ``place``) report through it and the pipeline builds on their
helpers; the Skill interface (``planner.skill``) runs the pipeline. Kept apart, none of them imports
another in a circle.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SkillStatus:
    """What a skill says about itself after ``act``: finished, failed (and why)."""

    done: bool = False
    failed: bool = False
    reason: str = ""
