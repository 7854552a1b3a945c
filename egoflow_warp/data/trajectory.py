"""Human-like object motions: lift, transport around obstacles, place, with minimum-jerk timing.

Geometry (room frame): the object rises from its resting pose (``lift``), slides out of an
enclosed support (shelf, cabinet) along its front direction, moves at a carrying height along
an A* path around the fixtures that meet the height band it sweeps (``transport``), and comes
down onto the goal the same way (``place``). The polyline's corners are rounded, and the
object's progress along it follows the minimum-jerk profile ``10 u^3 - 15 u^4 + 6 u^5`` over a
distance-dependent duration, between holds at rest. Rotation: yaw eases from the start yaw to
the goal yaw on the same profile; during transport only, a tilt bump (a few degrees of wobble,
or 60-100 degrees over the sink for pouring tasks) about a horizontal object axis.

The result is a *candidate*: :mod:`.synthetic` certifies it (no penetration, clearances) and
rejects it otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .episode import PHASE_LIFT, PHASE_PLACE, PHASE_REST, PHASE_TRANSPORT
from .kitchen_layout import Support
from .objects import CATEGORIES
from .planner import RoomGrid, astar, prune_path, resample_polyline, round_corners
from .tasks import Task, yaw_matrix

__all__ = ["Motion", "plan_motion", "minimum_jerk"]

_MAX_PEAK_SPEED = 2.0   # m/s, upper bound for a carried object
_CARRY_RANGE = (0.95, 1.35)  # m, preferred carrying heights of the object's centre


@dataclass
class Motion:
    """A candidate motion in the room frame: per-frame object centres, rotations and phase codes,
    and the rounded path polyline the centres follow."""

    positions: np.ndarray   # (T, 3)
    rotations: np.ndarray   # (T, 3, 3) object-to-room
    phase: np.ndarray       # (T,) uint8
    path: np.ndarray        # (K, 3) the rounded polyline


def _fail(why: dict[str, int] | None, reason: str) -> None:
    if why is not None:
        why[reason] = why.get(reason, 0) + 1
    return None


def minimum_jerk(u: np.ndarray) -> np.ndarray:
    """``10u^3 - 15u^4 + 6u^5`` on ``u`` clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _lift_height(sup: Support, size: np.ndarray, rng: np.random.Generator) -> float | None:
    """Vertical lift off ``sup``: the centre ends >= 5.5 cm above the surface, inside shelves
    >= 5.5 cm below the board above and with the box 1 cm clear of it."""
    hz = size[2] / 2
    lo = max(0.02, 0.055 - hz)
    if sup.approach == "top":
        return float(max(lo, rng.uniform(0.05, 0.12)))
    hi = min(sup.clear_height - size[2] - 0.01, sup.clear_height - hz - 0.055)
    if hi < lo:
        return None
    return float(rng.uniform(lo, min(hi, max(lo, 0.08))))


def _exit_point(sup: Support, p_lift: np.ndarray, reach: float) -> np.ndarray:
    """Where a ``front`` support is left: out along its front direction, ``reach`` past its front edge."""
    to_edge = sup.exit_distance - float((p_lift[:2] - sup.center[:2]) @ sup.front)
    out = p_lift.copy()
    out[:2] += sup.front * (to_edge + reach)
    return out


def _floor_below(grid: RoomGrid, xy: np.ndarray, radius: float, z: float) -> float:
    """Highest fixture top below height ``z`` within ``radius`` of ``xy`` (0 = the floor if none)."""
    i, j = grid.cell(xy)
    near = (grid.dist[:, i, j] <= radius) & (grid.z_hi <= z)
    return float(grid.z_hi[near].max()) if near.any() else 0.0


def _ceiling_above(grid: RoomGrid, xy: np.ndarray, radius: float, z: float) -> float:
    """Lowest fixture bottom above height ``z`` within ``radius`` of ``xy`` (``inf`` if none)."""
    i, j = grid.cell(xy)
    near = (grid.dist[:, i, j] <= radius) & (grid.z_lo > z)
    return float(grid.z_lo[near].min()) if near.any() else np.inf


def _nearest_free(free: np.ndarray, cell: tuple[int, int], *, radius: int = 3) -> tuple[int, int] | None:
    """``cell`` if free, else the nearest free cell within ``radius`` cells (row-major tie-break)."""
    if free[cell]:
        return cell
    i0, j0 = max(cell[0] - radius, 0), max(cell[1] - radius, 0)
    win = free[i0:cell[0] + radius + 1, j0:cell[1] + radius + 1]
    ii, jj = np.nonzero(win)
    if not len(ii):
        return None
    k = int(np.argmin((ii + i0 - cell[0]) ** 2 + (jj + j0 - cell[1]) ** 2))
    return int(ii[k] + i0), int(jj[k] + j0)


def plan_motion(task: Task, grid: RoomGrid, rng: np.random.Generator, *, num_frames: int = 80, fps: float = 20.0,
                history: int = 24, round_fixed: bool = False, why: dict[str, int] | None = None) -> Motion | None:
    """A candidate motion for ``task`` (room frame), or ``None`` when none is found (the reason is
    counted in ``why``)."""
    size = task.size
    spec = CATEGORIES[task.category]
    pour = task.pour_over is not None
    r_xy = float(np.hypot(size[0], size[1]) / 2)
    r_all = float(np.linalg.norm(size) / 2)
    reach_xy = r_all if pour else r_xy        # horizontal radius while carried (tilt enlarges it)
    half_z = r_all if pour else size[2] / 2 + 0.5 * r_xy * np.sin(np.deg2rad(10))
    ends = []
    for sup, rest in ((task.source, task.start), (task.target, task.goal)):
        lift = _lift_height(sup, size, rng)
        if lift is None:
            return _fail(why, "lift")
        p_lift = rest + np.array([0.0, 0.0, lift])
        exit_pt = _exit_point(sup, p_lift, r_xy + 0.08) if sup.approach == "front" else None
        ends.append((sup, rest, lift, p_lift, exit_pt))
    # carrying height: above every top-approach surface, below what hangs over it
    lo, hi = _CARRY_RANGE[0], np.inf
    for sup, rest, lift, p_lift, exit_pt in ends:
        if sup.approach == "top":
            lo = max(lo, p_lift[2], sup.center[2] + half_z + 0.09)
            hi = min(hi, _ceiling_above(grid, rest[:2], r_xy + 0.01, sup.center[2]) - half_z - 0.09)
        else:  # the vertical move in front of the support must clear what stands below/above it
            lo = max(lo, _floor_below(grid, exit_pt[:2], reach_xy + 0.01, exit_pt[2]) + half_z + 0.09)
            hi = min(hi, _ceiling_above(grid, exit_pt[:2], reach_xy + 0.01, exit_pt[2]) - half_z - 0.09)
    if pour:
        pour_xy = task.pour_over.center[:2] + 0.1 * task.pour_over.front
        lo = max(lo, task.pour_over.center[2] + 0.24 + half_z + 0.07)
        hi = min(hi, _ceiling_above(grid, pour_xy, reach_xy + 0.01, task.pour_over.center[2] + 0.24) - half_z - 0.09)
    hi = min(hi, max(_CARRY_RANGE[1], lo + 0.05))  # carried higher only when a high surface needs it
    if lo > hi:
        return _fail(why, "carry_height")
    zc = float(rng.uniform(lo, hi))
    band = (zc - half_z - 0.06, zc + half_z + 0.06)
    free = grid.free_mask(*band, max(reach_xy + 0.01, 0.055) + grid.resolution * 0.71)
    # A* legs between the carry-height points above the starts/exits (and over the sink)
    stops = [np.r_[(e[4] if e[4] is not None else e[3])[:2], zc] for e in ends]
    if pour:
        stops.insert(1, np.r_[pour_xy, zc])
    carry: list[np.ndarray] = []
    for a, b in zip(stops[:-1], stops[1:]):
        ca, cb = _nearest_free(free, grid.cell(a[:2])), _nearest_free(free, grid.cell(b[:2]))
        cells = astar(free, ca, cb) if ca is not None and cb is not None else None
        if cells is None:
            return _fail(why, "astar")
        cells = prune_path(free, cells)
        mids = [np.r_[grid.center(c), zc] for c in cells[int(ca == grid.cell(a[:2])):len(cells) - int(cb == grid.cell(b[:2]))]]
        carry += ([a] if not carry else []) + mids + [b]
    (_, p0, lift0, p1, e0), (_, g0, lift1, g1, e1) = ends
    poly = [p0, p1] + ([e0] if e0 is not None else []) + carry + ([e1] if e1 is not None else []) + [g1, g0]
    poly = np.asarray(poly)
    keep = np.r_[True, np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-6]
    poly = poly[keep]
    fixed = tuple(k for k in range(len(poly)) if round_fixed and (np.allclose(poly[k], p1) or np.allclose(poly[k], g1)))
    path = round_corners(poly, iterations=3, max_cut=0.12, fixed=fixed)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    # phase boundaries: reaching the lift height (and the front exit), leaving it on the way down
    up = path[:, 2] >= p1[2] - 1e-6    # first reached right after the lift (inside a shelf: while sliding out)
    down = path[:, 2] >= g1[2] - 1e-6  # last left right before setting down
    if not up.any() or not down.any():
        return _fail(why, "phase")
    s_lift, s_place = cum[int(np.argmax(up))], cum[len(path) - 1 - int(np.argmax(down[::-1]))]
    if s_place <= s_lift:
        return _fail(why, "phase_order")
    # timing: a distance-dependent duration between two holds at rest
    t_total = (num_frames - 1) / fps
    duration = float(np.clip(1.1 + 0.75 * length + rng.normal(0, 0.2), 1.4, t_total - 0.1))
    if 1.875 * length / duration > _MAX_PEAK_SPEED:
        duration = min(t_total, 1.875 * length / _MAX_PEAK_SPEED)
        if 1.875 * length / duration > _MAX_PEAK_SPEED + 1e-9:
            return _fail(why, "speed")
    spare = t_total - duration
    hold0 = float(rng.uniform(0.0, min(spare, 0.8 * history / fps)))
    t = np.arange(num_frames) / fps
    u = minimum_jerk((t - hold0) / duration)
    s = u * length
    positions = resample_polyline(path, s)
    phase = np.full(num_frames, PHASE_REST, dtype=np.uint8)
    moving = (s > 1e-9) & (s < length - 1e-9)
    phase[moving & (s < s_lift)] = PHASE_LIFT
    phase[moving & (s >= s_lift) & (s <= s_place)] = PHASE_TRANSPORT
    phase[moving & (s > s_place)] = PHASE_PLACE
    # rotations: yaw easing + tilt bump during transport
    dyaw = (task.goal_yaw - task.start_yaw + np.pi) % (2 * np.pi) - np.pi
    yaw = task.start_yaw + dyaw * u
    w = np.clip((s - s_lift) / (s_place - s_lift), 0.0, 1.0)
    if pour:
        s_pour = cum[int(np.argmin(np.linalg.norm(path[:, :2] - pour_xy, axis=1)))]
        wp_ = np.clip((s_pour - s_lift) / (s_place - s_lift), 0.1, 0.9)
        w = np.where(w <= wp_, 0.5 * w / wp_, 0.5 + 0.5 * (w - wp_) / (1 - wp_))
        amplitude, axis = np.deg2rad(rng.uniform(60, 100)), np.array([0.0, 1.0, 0.0])
    else:
        max_deg = {"upright": 4.0, "pourable": 4.0, "flat": 8.0, "elongated": 12.0}[spec.motion]
        amplitude = np.deg2rad(rng.uniform(0, max_deg))
        a = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(a), np.sin(a), 0.0])
    tilt = amplitude * np.sin(np.pi * w) ** 2
    rotations = np.stack([yaw_matrix(y) @ _axis_angle(axis, th) for y, th in zip(yaw, tilt)])
    return Motion(positions, rotations, phase, path)
