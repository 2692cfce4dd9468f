"""Moving obstacles: people and AGVs walking back and forth along lanes, moved kinematically.

They are mocap bodies with no contacts; the LiDAR sees them. Each walks its lane at its own speed
and turns back when its next position would come within ``yield_gap`` of the forklift, so a
collision with an obstacle is always the forklift driving into it. Their position along the lane
lives in ``data.userdata`` and so is part of the saved physics state.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hmer_data.envs.layout import WarehouseLayout
from hmer_data.envs.physics import ForkliftPhysics

PARK_Z = -10.0  # inactive obstacles wait under the floor, out of every ray's reach


@dataclass(frozen=True)
class ObstacleSpec:
    """One moving obstacle of a scenario."""

    lane: int
    kind: str  # "person" or "agv"
    radius: float  # [m]
    height: float  # [m]
    speed: float  # [m/s]
    s0: float  # initial position on the ping-pong cycle [0, 2 * lane length) [m]

    def to_dict(self) -> dict:
        return asdict(self)


KINDS = {  # radius, height, speed range
    "person": (0.3, 1.7, (0.3, 1.2)),
    "agv": (0.5, 0.6, (0.3, 1.0)),
}


def sample_obstacles(rng: np.random.Generator, layout: WarehouseLayout, count_range: tuple[int, int]) -> list[ObstacleSpec]:
    n = int(rng.integers(count_range[0], count_range[1] + 1))
    lanes = rng.choice(len(layout.lanes), size=n, replace=False)
    out = []
    for lane in lanes:
        kind = "person" if rng.random() < 0.5 else "agv"
        radius, height, (lo, hi) = KINDS[kind]
        length = layout.lanes[int(lane)].length
        out.append(ObstacleSpec(int(lane), kind, radius, height, float(rng.uniform(lo, hi)), float(rng.uniform(0, 2 * length))))
    return out


class ObstacleSet:
    """Places and advances the obstacles of one scenario."""

    def __init__(self, physics: ForkliftPhysics, layout: WarehouseLayout, yield_gap: float):
        self.ph = physics
        self.layout = layout
        self.yield_gap = yield_gap
        self.specs: list[ObstacleSpec] = []
        self.radii = np.zeros(0)

    def configure(self, specs: list[ObstacleSpec]) -> None:
        """Write sizes into the model and park the unused bodies."""
        m = self.ph.model
        self.specs = list(specs)
        self.radii = np.array([s.radius for s in specs])
        lanes = [self.layout.lanes[s.lane] for s in specs]
        # Per obstacle: start x, y, direction x, y, length, speed (plain floats for the hot path).
        self._lanes = [
            (ln.start[0], ln.start[1], ln.end[0] - ln.start[0], ln.end[1] - ln.start[1], ln.length, sp.speed)
            for ln, sp in zip(lanes, specs, strict=True)
        ]
        self._radii_list = [s.radius for s in specs]
        for i in range(len(self.ph.mocap_obstacles)):
            g = self.ph.geom_obstacles[i]
            if i < len(specs):
                s = specs[i]
                m.geom_size[g] = (s.radius, s.height / 2, 0.0)
                m.geom_pos[g] = (0.0, 0.0, s.height / 2)
                m.geom_rbound[g] = float(np.hypot(s.radius, s.height / 2))
                m.geom_rgba[g] = (0.85, 0.15, 0.15, 1.0) if s.kind == "person" else (0.95, 0.5, 0.1, 1.0)
            else:
                self.ph.data.mocap_pos[self.ph.mocap_obstacles[i]] = (0.0, 0.0, PARK_Z)

    def reset_positions(self) -> None:
        for i, spec in enumerate(self.specs):
            self.ph.data.userdata[i] = spec.s0
            x, y = self._point(i, spec.s0)
            self.ph.data.mocap_pos[self.ph.mocap_obstacles[i]] = (x, y, 0.0)

    def advance(self, dt: float, gap_fn) -> None:
        """Move each obstacle by speed * dt, turning back where it would crowd the forklift.

        ``gap_fn(points, radii)`` returns the gap between circles and the forklift footprint.
        Plain Python: for two to four obstacles it is several times cheaper than numpy.
        """
        n = len(self.specs)
        if not n:
            return
        ud = self.ph.data.userdata
        lanes = self._lanes
        s_now = [float(ud[i]) for i in range(n)]
        s_next = [(s_now[i] + lanes[i][5] * dt) % (2 * lanes[i][4]) for i in range(n)]
        gaps = gap_fn([self._point(i, s_next[i]) for i in range(n)], self._radii_list)
        mocap = self.ph.data.mocap_pos
        for i in range(n):
            if gaps[i] < self.yield_gap:
                # Turn back: the mirrored cycle position is the same point, walking the other way.
                s_next[i] = (2 * lanes[i][4] - s_now[i]) % (2 * lanes[i][4])
            ud[i] = s_next[i]
            x, y = self._point(i, s_next[i])
            mocap[self.ph.mocap_obstacles[i]] = (x, y, 0.0)

    def _point(self, i: int, s_along: float) -> list[float]:
        ax, ay, dx, dy, length, _ = self._lanes[i]
        s = s_along % (2 * length)
        t = s / length if s <= length else 2 - s / length
        return [ax + t * dx, ay + t * dy]
