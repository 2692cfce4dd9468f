"""Occupancy grid of the static map, its clearance field, and A* over it."""

from __future__ import annotations

import heapq
import math

import cv2
import numpy as np

from hmer_data.envs.layout import WarehouseLayout

_NEIGHBOURS = [(dx, dy, math.hypot(dx, dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]


class OccupancyGrid:
    """A ``resolution``-metre grid of the static map (walls, racks, dock station).

    ``clearance[i, j]`` is the distance [m] from cell (i = x index, j = y index) to the nearest
    occupied cell. Moving obstacles are not in it; temporary blockages can be added.
    """

    def __init__(self, layout: WarehouseLayout, resolution: float = 0.1):
        self.layout = layout
        self.res = resolution
        self.origin = -layout.half_extent
        self.n = int(round(2 * layout.half_extent / resolution))
        occ = np.zeros((self.n, self.n), dtype=np.uint8)
        for b in layout.static_boxes():
            self._fill(occ, b.center[0] - b.half[0], b.center[0] + b.half[0], b.center[1] - b.half[1], b.center[1] + b.half[1])
        occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1  # the walls' inner faces
        self.static = occ
        self.static_clearance = cv2.distanceTransform((occ == 0).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64) * resolution
        self.blocked = np.zeros_like(occ)
        self._update()

    def _fill(self, occ: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> None:
        i0, i1 = self.cell(x0, y0), self.cell(x1, y1)
        occ[max(i0[0], 0) : min(i1[0], self.n - 1) + 1, max(i0[1], 0) : min(i1[1], self.n - 1) + 1] = 1

    def _update(self) -> None:
        free = ((self.static | self.blocked) == 0).astype(np.uint8)
        self.clearance = cv2.distanceTransform(free, cv2.DIST_L2, 5).astype(np.float64) * self.res

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return int((x - self.origin) / self.res), int((y - self.origin) / self.res)

    def point(self, i: int, j: int) -> tuple[float, float]:
        return self.origin + (i + 0.5) * self.res, self.origin + (j + 0.5) * self.res

    def clearance_at(self, x: float, y: float) -> float:
        i, j = self.cell(x, y)
        if not (0 <= i < self.n and 0 <= j < self.n):
            return 0.0
        return float(self.clearance[i, j])

    def is_static(self, xy: np.ndarray, tol: float) -> np.ndarray:
        """Whether each world point (N, 2) lies within ``tol`` of the static map."""
        ij = ((xy - self.origin) / self.res).astype(int)
        inside = (ij >= 0).all(axis=1) & (ij < self.n).all(axis=1)
        out = np.ones(len(xy), dtype=bool)
        ii = np.clip(ij, 0, self.n - 1)
        static_clear = self.static_clearance[ii[:, 0], ii[:, 1]]
        out[inside] = static_clear[inside] <= tol
        return out

    def set_blocked(self, points: np.ndarray, radius: float) -> None:
        """Mark discs around world points as temporarily blocked (e.g. a standing obstacle)."""
        self.blocked[:] = 0
        r = max(1, int(math.ceil(radius / self.res)))
        for x, y in points:
            i, j = self.cell(x, y)
            cv2.circle(self.blocked, (j, i), r, 1, -1)  # cv2 uses (col, row) = (j, i)
        self._update()

    def clear_blocked(self) -> None:
        if self.blocked.any():
            self.blocked[:] = 0
            self._update()

    def astar(
        self, start: tuple[float, float], goal: tuple[float, float], min_clear: float, pref_clear: float
    ) -> list[tuple[float, float]] | None:
        """Shortest path keeping ``min_clear`` from obstacles, penalising less than ``pref_clear``.

        Start and goal cells are allowed below ``min_clear`` (the vehicle may already be there).
        Returns world points from start to goal, or None when no path exists.
        """
        s, g = self.cell(*start), self.cell(*goal)
        clear = self.clearance
        n = self.n
        penalty = np.clip((pref_clear - clear) / max(pref_clear - min_clear, 1e-6), 0.0, 1.0) * 4.0
        ok = clear >= min_clear
        ok[s] = ok[g] = True
        gx, gy = g
        best = {s: 0.0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        heap = [(math.hypot(s[0] - gx, s[1] - gy), 0.0, s)]
        while heap:
            _, cost, cur = heapq.heappop(heap)
            if cur == g:
                path = [cur]
                while cur in parent:
                    cur = parent[cur]
                    path.append(cur)
                return [self.point(i, j) for i, j in reversed(path)]
            if cost > best.get(cur, math.inf):
                continue
            ci, cj = cur
            for di, dj, step in _NEIGHBOURS:
                ni, nj = ci + di, cj + dj
                if not (0 <= ni < n and 0 <= nj < n) or not ok[ni, nj]:
                    continue
                nc = cost + step * (1.0 + penalty[ni, nj])
                if nc < best.get((ni, nj), math.inf):
                    best[(ni, nj)] = nc
                    parent[(ni, nj)] = cur
                    heapq.heappush(heap, (nc + math.hypot(ni - gx, nj - gy), nc, (ni, nj)))
        return None


def simplify(path: list[tuple[float, float]], spacing: float = 0.5) -> np.ndarray:
    """Resample a grid path to roughly even spacing (keeps the end points)."""
    p = np.asarray(path)
    if len(p) < 2:
        return p
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)
    # Smooth the staircase of the 8-connected grid a little, keeping the ends fixed.
    for _ in range(3):
        out[1:-1] = 0.25 * out[:-2] + 0.5 * out[1:-1] + 0.25 * out[2:]
    return out
