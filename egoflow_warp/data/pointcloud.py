"""Scene point clouds: surface samples of the fixture boxes, egocentric visibility, sensor noise.

:func:`scene_point_cloud` samples the fixtures' surfaces area-uniformly (trimesh), keeps the
points visible from at least one head pose (inside its field of view and with a clear line of
sight, by ray casting against a ``wp.Mesh`` of the fixtures: :mod:`egoflow_warp.kernels.raycast`),
and adds depth-dependent Gaussian noise, like an accumulated egocentric SLAM map.
"""

from __future__ import annotations

import numpy as np

__all__ = ["boxes_mesh", "sample_surface", "visible_mask", "look_at", "scene_point_cloud"]


def boxes_mesh(centers: np.ndarray, sizes: np.ndarray, rotations: np.ndarray):
    """One ``trimesh.Trimesh`` with the 12 triangles of every box ``(M,)`` (metres)."""
    import trimesh

    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    verts = np.einsum("mij,mvj->mvi", rotations, unit.vertices[None] * sizes[:, None, :]) + centers[:, None, :]
    faces = unit.faces[None] + (np.arange(len(centers)) * len(unit.vertices))[:, None, None]
    return trimesh.Trimesh(verts.reshape(-1, 3), faces.reshape(-1, 3), process=False)


def sample_surface(mesh, count: int, seed: int) -> np.ndarray:
    """``count`` area-uniform surface points ``(count, 3)`` of ``mesh`` (deterministic in ``seed``)."""
    import trimesh

    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float64)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world ``(4, 4)``: OpenCV axes (x right, y down, z forward) looking from ``eye`` at ``target``."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, eye
    return pose


def visible_mask(mesh, head_poses: np.ndarray, points: np.ndarray, *, fov_deg: float = 110.0, max_range: float = 6.0) -> np.ndarray:
    """``(N,)`` bool: point inside the circular field of view (``fov_deg`` full angle) and within
    ``max_range`` of some head pose, with an unobstructed line of sight to it."""
    from egoflow_warp.kernels.raycast import build_mesh, segment_visibility

    wmesh = build_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    cos_half = np.cos(np.deg2rad(fov_deg) / 2)
    seen = np.zeros(len(points), dtype=bool)
    for pose in head_poses:
        eye, fwd = pose[:3, 3], pose[:3, 2]
        d = points - eye
        dist = np.linalg.norm(d, axis=1)
        cand = np.flatnonzero(~seen & (dist < max_range) & ((d @ fwd) > cos_half * dist))
        if len(cand):
            ok = segment_visibility(wmesh, np.broadcast_to(eye, (len(cand), 3)), points[cand])
            seen[cand[ok]] = True
    return seen


def scene_point_cloud(centers: np.ndarray, sizes: np.ndarray, rotations: np.ndarray, head_poses: np.ndarray | None,
                      rng: np.random.Generator, *, num_samples: int = 60000, max_points: int = 16384,
                      noise_std: float = 0.003, noise_per_metre: float = 0.002) -> np.ndarray:
    """A noisy scene cloud ``(N <= max_points, 3)`` float32 of the boxes ``(M,)``.

    With ``head_poses (V, 4, 4)`` only egocentrically visible samples are kept (else all surface
    samples, hidden faces included). Noise: isotropic Gaussian with std ``noise_std +
    noise_per_metre * distance to the nearest head`` (metres).
    """
    mesh = boxes_mesh(centers, sizes, rotations)
    pts = sample_surface(mesh, num_samples, int(rng.integers(2**31 - 1)))
    if head_poses is not None and len(head_poses):
        pts = pts[visible_mask(mesh, head_poses, pts)]
        eyes = head_poses[:, :3, 3]
        depth = np.linalg.norm(pts[:, None, :] - eyes[None], axis=-1).min(axis=1)
    else:
        depth = np.zeros(len(pts))
    if len(pts) > max_points:
        keep = np.sort(rng.choice(len(pts), max_points, replace=False))
        pts, depth = pts[keep], depth[keep]
    sigma = noise_std + noise_per_metre * depth
    return (pts + rng.normal(size=pts.shape) * sigma[:, None]).astype(np.float32)
