"""Exact oriented-box / oriented-box separation and penetration depth (separating axis theorem).

Vectorised numpy, used to certify the synthetic ground truth. For two boxes the signed
separation along a unit axis ``L`` is ``|(c_b - c_a).L| - r_a(L) - r_b(L)`` with the projection
radius ``r(L) = sum_i h_i |R[:, i].L|``. Over the 15 SAT axes (3 face normals of each box and
the 9 edge-edge cross products):

* ``sep = max_axes gap > 0``  -> the boxes are disjoint (do not touch), and ``sep`` is a lower
  bound on their distance;
* ``sep <= 0``                -> they overlap, and ``-sep`` is the exact penetration depth
  (minimum translation distance): the MTD direction of two convex polyhedra is a face normal
  of one of them or a cross product of an edge pair, all of which are among the 15 axes.

Cross-product axes of (near-)parallel edges are degenerate; they are skipped (their faces are
covered by the face-normal axes).
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_separation", "box_pair_separation", "point_box_sdf"]

_DEGENERATE = 1e-6


def box_pair_separation(
    center_a: np.ndarray, half_a: np.ndarray, rot_a: np.ndarray,
    center_b: np.ndarray, half_b: np.ndarray, rot_b: np.ndarray,
) -> np.ndarray:
    """SAT separation ``(K,)`` of the box pairs ``(a[k], b[k])`` (all inputs with leading dim ``K``).

    Positive: the boxes are disjoint and the value is the largest gap over the 15 axes (a lower
    bound on their distance); ``<= 0``: overlapping, penetration depth ``-value`` (exact).
    """
    ca, ha, Ra = (np.asarray(x, dtype=np.float64) for x in (center_a, half_a, rot_a))
    cb, hb, Rb = (np.asarray(x, dtype=np.float64) for x in (center_b, half_b, rot_b))
    axes_a, axes_b = np.swapaxes(Ra, -1, -2), np.swapaxes(Rb, -1, -2)  # (K, 3 axes, 3)
    cross = np.cross(axes_a[:, :, None, :], axes_b[:, None, :, :]).reshape(-1, 9, 3)
    norm = np.linalg.norm(cross, axis=-1, keepdims=True)
    ok_cross = norm[..., 0] > _DEGENERATE
    axes = np.concatenate([axes_a, axes_b, cross / np.where(norm > _DEGENERATE, norm, 1.0)], axis=1)  # (K, 15, 3)
    ra = (np.abs(axes @ Ra) @ ha[:, :, None])[..., 0]  # (K, 15): sum_i h_i |axis . R[:, i]|
    rb = (np.abs(axes @ Rb) @ hb[:, :, None])[..., 0]
    d = np.abs((axes @ (cb - ca)[:, :, None])[..., 0])
    gap = d - ra - rb
    valid = np.concatenate([np.ones((len(ca), 6), dtype=bool), ok_cross], axis=1)
    return np.where(valid, gap, -np.inf).max(axis=1)


def box_separation(
    center_a: np.ndarray, half_a: np.ndarray, rot_a: np.ndarray,
    center_b: np.ndarray, half_b: np.ndarray, rot_b: np.ndarray,
) -> np.ndarray:
    """Pairwise separation ``(P, M)`` in metres between boxes ``a`` ``(P,)`` and ``b`` ``(M,)``.

    ``center (K, 3)``, ``half`` = half extents ``(K, 3)``, ``rot (K, 3, 3)`` box-to-world
    (columns are the box axes). Positive: disjoint, and the value is a lower bound on the
    distance; ``<= 0``: touching/overlapping with exact penetration depth ``-value``.
    Broad phase: pairs whose bounding spheres are apart get the (positive) sphere gap; the
    others the SAT value of :func:`box_pair_separation`.
    """
    ca, ha, Ra = (np.asarray(x, dtype=np.float64) for x in (center_a, half_a, rot_a))
    cb, hb, Rb = (np.asarray(x, dtype=np.float64) for x in (center_b, half_b, rot_b))
    ra, rb = np.linalg.norm(ha, axis=1), np.linalg.norm(hb, axis=1)
    sphere_gap = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=-1) - ra[:, None] - rb[None, :]
    out = sphere_gap.copy()
    i, j = np.nonzero(sphere_gap <= 0)
    if len(i):
        out[i, j] = box_pair_separation(ca[i], ha[i], Ra[i], cb[j], hb[j], Rb[j])
    return out


def point_box_sdf(points: np.ndarray, center: np.ndarray, half: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Signed distance ``(P, M)`` from ``points (P, 3)`` to each box ``(M,)`` (negative inside), metres."""
    p = np.asarray(points, dtype=np.float64)
    local = np.einsum("mxi,pmx->pmi", np.asarray(rot, dtype=np.float64), p[:, None, :] - np.asarray(center)[None])
    q = np.abs(local) - np.asarray(half)[None]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside
