"""Matplotlib drawing of oriented boxes and 6DoF trajectories (top-down and 3D).

matplotlib is an optional dependency (``pip install egoflow-warp[plot]``); it is imported by the
caller, these functions only receive axes. Inputs may be torch tensors or numpy arrays.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from .geometry import rot6d_to_matrix
from .scene import Boxes

__all__ = [
    "require_matplotlib",
    "draw_boxes_topdown",
    "draw_boxes_3d",
    "draw_trajectory_topdown",
    "draw_trajectory_3d",
    "draw_object_frames_3d",
    "set_equal_3d",
]

# the 12 edges of a box, as pairs of corner indices of Boxes.corners() (bit k = axis k sign)
_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
# the 4 corners of the bottom face (z-) in order around the face
_BOTTOM = [0, 1, 3, 2]


def require_matplotlib():
    """Import ``matplotlib.pyplot`` with the non-interactive Agg backend, or fail clearly."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install 'egoflow-warp[plot]'") from e
    return plt


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def _positions(traj: Any) -> np.ndarray:
    t = _np(traj)
    if t.ndim != 2 or t.shape[-1] not in (3, 9):
        raise ValueError(f"traj: expected shape (T, 3) or (T, 9), got {t.shape}")
    return t[:, :3]


def _valid_corners(boxes: Boxes) -> np.ndarray:
    if boxes.center.dim() != 2:
        raise ValueError(f"boxes: expected an unbatched Boxes (M,), got batch shape {tuple(boxes.batch_shape)}")
    return _np(boxes.corners()[boxes.valid])  # (V, 8, 3)


def draw_boxes_topdown(ax, boxes: Boxes, *, color: Any = "0.55", alpha: float = 0.25, colors: Sequence[Any] | None = None,
                       edgecolor: Any = "0.25", linewidth: float = 0.6, zorder: int = 1) -> None:
    """Footprints (bottom faces) of the valid boxes on the x-y plane, higher boxes drawn last.

    ``colors`` (one per valid box) overrides ``color``.
    """
    from matplotlib.patches import Polygon

    corners = _valid_corners(boxes)
    order = np.argsort(corners[:, :, 2].max(axis=1), kind="stable")
    for i in order:
        fc = colors[i] if colors is not None else color
        poly = Polygon(corners[i, _BOTTOM, :2], closed=True, facecolor=fc, edgecolor=edgecolor,
                       alpha=alpha, linewidth=linewidth, zorder=zorder)
        ax.add_patch(poly)
    if len(corners):
        lo, hi = corners[..., :2].reshape(-1, 2).min(0), corners[..., :2].reshape(-1, 2).max(0)
        ax.update_datalim(np.stack([lo, hi]))
        ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_boxes_3d(ax, boxes: Boxes, *, color: Any = "0.45", alpha: float = 0.5, linewidth: float = 0.6,
                  colors: Sequence[Any] | None = None) -> None:
    """Wireframes of the valid boxes on a 3D axis (``projection='3d'``)."""
    corners = _valid_corners(boxes)
    for i, c in enumerate(corners):
        col = colors[i] if colors is not None else color
        for a, b in _EDGES:
            ax.plot(*zip(c[a], c[b]), color=col, alpha=alpha, linewidth=linewidth)


def draw_trajectory_topdown(ax, traj: Any, *, color: Any = "C0", label: str | None = None, linewidth: float = 2.0,
                            marker_every: int = 0, history: int = 0, zorder: int = 3) -> None:
    """A trajectory's positions on the x-y plane; start (o) and end (*) marked.

    ``history > 0`` draws the first ``history`` frames dashed (observed part).
    """
    p = _positions(traj)
    if history > 0:
        ax.plot(p[: history + 1, 0], p[: history + 1, 1], "--", color=color, linewidth=linewidth * 0.8, zorder=zorder)
        ax.plot(p[history:, 0], p[history:, 1], "-", color=color, linewidth=linewidth, label=label, zorder=zorder)
    else:
        ax.plot(p[:, 0], p[:, 1], "-", color=color, linewidth=linewidth, label=label, zorder=zorder)
    if marker_every > 0:
        ax.plot(p[::marker_every, 0], p[::marker_every, 1], ".", color=color, markersize=4, zorder=zorder)
    ax.plot(p[0, 0], p[0, 1], "o", color=color, markersize=6, markeredgecolor="k", zorder=zorder + 1)
    ax.plot(p[-1, 0], p[-1, 1], "*", color=color, markersize=10, markeredgecolor="k", zorder=zorder + 1)


def draw_trajectory_3d(ax, traj: Any, *, color: Any = "C0", label: str | None = None, linewidth: float = 2.0,
                       history: int = 0) -> None:
    """A trajectory's positions on a 3D axis; start (o) and end (*) marked."""
    p = _positions(traj)
    if history > 0:
        ax.plot(p[: history + 1, 0], p[: history + 1, 1], p[: history + 1, 2], "--", color=color, linewidth=linewidth * 0.8)
        p_main = p[history:]
    else:
        p_main = p
    ax.plot(p_main[:, 0], p_main[:, 1], p_main[:, 2], "-", color=color, linewidth=linewidth, label=label)
    ax.scatter(*p[0], color=color, s=30, edgecolors="k", depthshade=False)
    ax.scatter(*p[-1], color=color, s=70, marker="*", edgecolors="k", depthshade=False)


def draw_object_frames_3d(ax, traj: Any, *, every: int = 10, length: float = 0.08) -> None:
    """Object axes (x red, y green, z blue) every ``every`` frames of a ``(T, 9)`` trajectory."""
    t = torch.as_tensor(_np(traj))
    if t.dim() != 2 or t.shape[-1] != 9:
        raise ValueError(f"traj: expected shape (T, 9), got {tuple(t.shape)}")
    R = rot6d_to_matrix(t[::every, 3:]).numpy()
    p = t[::every, :3].numpy()
    for axis, col in enumerate(("r", "g", "b")):
        d = R[:, :, axis] * length
        ax.quiver(p[:, 0], p[:, 1], p[:, 2], d[:, 0], d[:, 1], d[:, 2], color=col, linewidth=0.8)


def set_equal_3d(ax, points: Any) -> None:
    """Equal scale on the three axes of a 3D plot, fitted to ``points (N, 3)``."""
    pts = _np(points).reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
