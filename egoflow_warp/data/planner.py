"""Path planning for carried objects: A* on a 2-D occupancy grid at carrying height, then smoothing.

The room is rasterised once (:class:`RoomGrid`: per-fixture 2-D distance fields of the fixtures'
footprints, room frame). For one motion, the fixtures whose height range meets the band swept
by the object are selected, inflated by the object's horizontal radius plus a margin, and A*
(8-connected, octile heuristic, deterministic tie-breaking) finds a grid path. The path is then
shortened by line-of-sight pruning and its corners are rounded (Chaikin corner cutting with a
bounded cut length), so the object follows smooth, human-like curves around obstacles.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

__all__ = ["RoomGrid", "astar", "prune_path", "round_corners", "resample_polyline"]

_SQRT2 = float(np.sqrt(2.0))


@dataclass
class RoomGrid:
    """Footprint distance fields ``dist (M, NX, NY)`` (metres, >= 0) on a grid of ``resolution`` m.

    Cell ``(i, j)`` has centre ``origin + (i + 0.5, j + 0.5) * resolution``. ``z_lo/z_hi (M,)`` are
    the fixtures' vertical extents (of their rotated boxes).
    """

    origin: np.ndarray
    resolution: float
    dist: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray

    @classmethod
    def build(cls, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, extent: tuple[float, float], *, resolution: float = 0.05) -> "RoomGrid":
        """Rasterise yaw-rotated boxes ``(M,)`` over ``[0, extent[0]] x [0, extent[1]]``."""
        nx, ny = int(np.ceil(extent[0] / resolution)), int(np.ceil(extent[1] / resolution))
        origin = np.zeros(2)
        xs = origin[0] + (np.arange(nx) + 0.5) * resolution
        ys = origin[1] + (np.arange(ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        rel = np.stack([gx, gy], -1)[None] - centers[:, None, None, :2]  # (M, NX, NY, 2)
        c, s = np.cos(yaws)[:, None, None], np.sin(yaws)[:, None, None]
        lx = np.abs(c * rel[..., 0] + s * rel[..., 1]) - sizes[:, None, None, 0] / 2
        ly = np.abs(-s * rel[..., 0] + c * rel[..., 1]) - sizes[:, None, None, 1] / 2
        dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))  # 0 inside the footprint
        return cls(origin, resolution, dist.astype(np.float32), centers[:, 2] - sizes[:, 2] / 2, centers[:, 2] + sizes[:, 2] / 2)

    @property
    def shape(self) -> tuple[int, int]:
        return self.dist.shape[1], self.dist.shape[2]

    def free_mask(self, z_lo: float, z_hi: float, inflation: float) -> np.ndarray:
        """``(NX, NY)`` bool: cells whose centre is farther than ``inflation`` from every footprint
        of a fixture overlapping the height band ``[z_lo, z_hi]``."""
        sel = (self.z_hi > z_lo) & (self.z_lo < z_hi)
        if not sel.any():
            return np.ones(self.shape, dtype=bool)
        return self.dist[sel].min(axis=0) > inflation

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        ij = np.floor((np.asarray(xy) - self.origin) / self.resolution).astype(int)
        return int(np.clip(ij[0], 0, self.shape[0] - 1)), int(np.clip(ij[1], 0, self.shape[1] - 1))

    def center(self, ij: tuple[int, int]) -> np.ndarray:
        return self.origin + (np.asarray(ij, float) + 0.5) * self.resolution


def astar(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int], *, max_expansions: int = 20000) -> list[tuple[int, int]] | None:
    """Shortest 8-connected path of free cells from ``start`` to ``goal`` (both included), or ``None``.

    Diagonal moves may not cut the corner of a blocked cell. Ties in the priority queue break by
    insertion order, so the result is deterministic.
    """
    nx, ny = free.shape
    if not (free[start] and free[goal]):
        return None
    free_list = free.tolist()
    gx, gy = goal

    def h(i: int, j: int) -> float:
        dx, dy = abs(i - gx), abs(j - gy)
        return (dx + dy) + (_SQRT2 - 2.0) * min(dx, dy)

    moves = ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, _SQRT2), (1, -1, _SQRT2), (-1, 1, _SQRT2), (-1, -1, _SQRT2))
    g = {start: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(h(*start), 0, start)]
    counter, closed = 1, set()
    while heap:
        _, _, cur = heapq.heappop(heap)
        if cur == goal:
            path = [cur]
            while cur in parent:
                cur = parent[cur]
                path.append(cur)
            return path[::-1]
        if cur in closed:
            continue
        closed.add(cur)
        if len(closed) > max_expansions:
            return None
        ci, cj = cur
        gc = g[cur]
        for di, dj, cost in moves:
            ni, nj = ci + di, cj + dj
            if not (0 <= ni < nx and 0 <= nj < ny) or not free_list[ni][nj]:
                continue
            if di and dj and not (free_list[ci + di][cj] and free_list[ci][cj + dj]):
                continue
            nb = (ni, nj)
            ng = gc + cost
            if ng < g.get(nb, np.inf):
                g[nb] = ng
                parent[nb] = cur
                heapq.heappush(heap, (ng + h(ni, nj), counter, nb))
                counter += 1
    return None


def _segment_free(free: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether every cell sampled at quarter-cell steps along the grid segment ``a -> b`` is free."""
    n = int(np.ceil(np.abs(b - a).max() * 4)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.rint(a + t * (b - a)).astype(int)
    return bool(free[pts[:, 0], pts[:, 1]].all())


def prune_path(free: np.ndarray, cells: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Greedy line-of-sight shortcutting: keep a cell only if the next kept one is not visible."""
    if len(cells) <= 2:
        return list(cells)
    arr = np.asarray(cells, float)
    out = [0]
    i = 0
    while i < len(cells) - 1:
        j = len(cells) - 1
        while j > i + 1 and not _segment_free(free, arr[i], arr[j]):
            j -= 1
        out.append(j)
        i = j
    return [cells[k] for k in out]


def round_corners(points: np.ndarray, *, iterations: int = 3, max_cut: float = 0.12, fixed: tuple[int, ...] = ()) -> np.ndarray:
    """Chaikin corner cutting of a polyline ``(K, D)``; the end points (and indices in ``fixed``) stay.

    At each interior corner the two new points are ``min(1/4 of the segment, max_cut)`` from the
    corner, so a path never moves by more than ``max_cut`` from its original corners.
    """
    pts = np.asarray(points, float)
    keep = np.zeros(len(pts), dtype=bool)
    keep[[0, len(pts) - 1, *fixed]] = True
    for _ in range(iterations):
        if len(pts) < 3:
            return pts
        new, new_keep = [pts[0]], [True]
        for k in range(1, len(pts) - 1):
            p, a, b = pts[k], pts[k - 1], pts[k + 1]
            if keep[k]:
                new.append(p)
                new_keep.append(True)
                continue
            da, db = a - p, b - p  # cut lengths bounded by a fraction of each segment and by max_cut
            la, lb = np.linalg.norm(da), np.linalg.norm(db)
            ca = min(0.25 * la, max_cut) / max(la, 1e-12)
            cb = min(0.25 * lb, max_cut) / max(lb, 1e-12)
            new += [p + ca * da, p + cb * db]
            new_keep += [False, False]
        new.append(pts[-1])
        new_keep.append(True)
        pts, keep = np.asarray(new), np.asarray(new_keep)
    return pts


def resample_polyline(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s (T,)`` along the polyline ``(K, D)`` (linear interpolation)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    out = np.empty((len(s), points.shape[1]))
    for d in range(points.shape[1]):
        out[:, d] = np.interp(s, cum, points[:, d])
    return out
